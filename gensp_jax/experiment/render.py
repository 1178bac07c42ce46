"""`gensp-render`: a trained run's policies played on its tasks, as a video (the MuJoCo families)
or as a plot of state and action trajectories against the Riccati-optimal ones (the linear
families).

    gensp-render RUN_DIR [--population generalist[,specialists,dr_generalist,hybrid]] [--tasks 0,3]
                 [--episodes K] [--split train|heldout] [--out FILE.mp4|.gif|.png]
                 [--width W] [--height H] [--camera auto|NAME] [--seed S]

The episodes are the evaluation's: the newest checkpoint that restores (`build.restore_run`),
each population's deterministic policy (`Trainer.act`, the one `gensp-eval` scores), episode e
of task i drawn from the key `split(fold_in(PRNGKey(seed), i), K)[e]` with the run's `eval.seed`
by default, so the return shown at an episode's end is the return `gensp-eval` counts for that
episode (`render_trajectories`; the library's `train.rollout.episode_trajectory`).

A video has one tile per (population, task): populations down, tasks across, each tile labelled
with its population, task and the discounted return collected so far. Its frames are each
episode's reset state and the state after each of its H steps, episode after episode: K (H + 1)
frames at the env's control rate (fps = 1 / dt). Each task is drawn from its own model: the
fields of the task's `mjx.Model` that the family changes (masses, link positions, gears ...)
written onto a copy of the host `MjModel` (`task_models`), rods stretched to the task's length
(`stretch_rods`), the reacher's target drawn as a marker.

Offscreen OpenGL: the backend is `MUJOCO_GL` (egl, the default when it is unset; osmesa for pure
software rendering; glfw needs a display), read when the first frame is drawn, whatever was
imported before. Videos need the `video` extra (`pip install -e ".[video]"`: mediapy and the
ffmpeg binary of imageio-ffmpeg) for mp4; gif goes through Pillow. `render_frames` returns the
frames as an array without either (a notebook shows them with `mediapy.show_video`).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import io
import math
import os
import secrets
import warnings
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from gensp_jax import evaluate as ev
from gensp_jax import sharding
from gensp_jax.errors import ConfigError
from gensp_jax.experiment.build import Experiment, load_experiment, restore_state
from gensp_jax.experiment.cli import ArgumentParser, guarded
from gensp_jax.experiment.config import SPLITS
from gensp_jax.experiment.evaluation import split_family
from gensp_jax.experiment.loop import enable_compilation_cache
from gensp_jax.experiment.rundir import check_writable, created_dirs
from gensp_jax.oracles import is_linear, oracle_returns
from gensp_jax.tasks.base import Env, TaskFamily
from gensp_jax.tasks.embodiment import PaddedEnv
from gensp_jax.tasks.mjx.base import MJXEnv
from gensp_jax.tasks.mjx.brax_adapter import BraxTaskEnv
from gensp_jax.tasks.mjx.mjcf import MJCFEnv
from gensp_jax.tasks.mjx.reacher import ReacherEnv
from gensp_jax.population import POPULATIONS, hybrid_trained
from gensp_jax.train.base import policy_state
from gensp_jax.train.rollout import Trajectory, episode_trajectory

VIDEO_FORMATS = (".mp4", ".gif")
PLOT_FORMATS = (".png", ".pdf", ".svg")
VIDEO_EXTRA = 'pip install -e ".[video]"'
GL_BACKENDS = ("egl", "osmesa", "glfw")
DEFAULT_GL = "egl"
MAX_SIZE = 4096  # pixels a tile side may have
MARKER_RGBA = (0.85, 0.15, 0.15, 1.0)  # task data drawn into the scene (a reach target)
PIN_RGBA = (0.15, 0.15, 0.2, 1.0)      # hinge anchors
ROBOT_RGBA = (0.2, 0.45, 0.75, 1.0)    # geoms left at MuJoCo's default grey
BACKGROUND_TOP = (236, 240, 245)       # where nothing is drawn: a light vertical gradient
BACKGROUND_BOTTOM = (200, 207, 217)
BORDER_RGB = (120, 126, 138)          # where tiles meet
TEXT_LINES = 2                         # the caption: population and task; step and return


# ----------------------------------------------------------------------------- playing episodes


class Actor(NamedTuple):
    """One population's deterministic policy as the evaluation runs it: `policy_fn(params, obs,
    task_id, descriptor, t) -> action`, its `params` (leading `[N]`, one per task, when
    `per_task`), and the `family` whose task ids and descriptors it is shown (specialists: task
    id 0, their context is none)."""

    policy_fn: Callable
    params: Any
    per_task: bool
    family: TaskFamily


def population_actor(exp: Experiment, state, population: str, family: TaskFamily) -> Actor:
    """`population`'s policy on `family` as `evaluation._returns` plays it: task i's specialist is
    `family.task_ids[i]`'s (the nearest training task's on held-out tasks)."""
    if population == "generalist":
        return Actor(ev.trainer_policy_fn(exp.generalist.act), policy_state(state.generalist), False, family)
    if population in ("specialists", "hybrid"):  # task i's specialist / hybrid head
        trainer, states = (exp.specialist, state.specialists) if population == "specialists" else (exp.hybrid,
                                                                                                    state.hybrid)
        specialists, seen = ev.specialists_on(family, policy_state(states))
        return Actor(ev.trainer_policy_fn(trainer.act), specialists, True, seen)
    return Actor(ev.trainer_policy_fn(exp.dr_generalist.act), policy_state(state.dr_generalist), False, family)


def riccati_actor(env: Env, family: TaskFamily) -> Actor:
    """The Riccati-optimal time-varying policy of each task of a linear family."""
    return Actor(ev.riccati_policy_fn, ev.riccati_gains(env, family), True, family)


def member_env(env: Env, family: TaskFamily, task: int) -> Env:
    """The env that plays `task` (its embodiment's member env in a family of several)."""
    return env if env.members is None else env.members[int(family.embodiment()[task])]


def render_trajectories(env: Env, actor: Actor, family: TaskFamily, tasks: Sequence[int], key, episodes: int,
                        record: Callable[[Env], Callable] | None = None) -> Trajectory:
    """`[T, episodes, ...]` host trajectories of the tasks `tasks` (indices into `family`, all
    of one embodiment) under `actor`, on the evaluation's episodes: task i's come from
    `split(fold_in(key, i), episodes)`, as `evaluate.task_returns` draws them. One jitted
    program, vmapped over tasks and episodes; `record(env) -> (state -> what to keep)` of the
    embodiment's env (`episode_trajectory`'s `record`; default all of it)."""
    idx = np.asarray(tasks, np.int32)
    params = jax.tree.map(lambda x: jnp.asarray(x)[idx], actor.params) if actor.per_task else actor.params
    seen = actor.family.take(idx)  # the tasks' parameters, with the ids and descriptors the actor sees

    def episode(env_g, act, task, task_id, descriptor, k):
        return episode_trajectory(env_g, act, task, task_id, descriptor, k, None if record is None else record(env_g))

    play = lambda p, fam, key: ev.task_returns(env, actor.policy_fn, p, fam, key, episodes, actor.per_task,
                                               episode=episode, indices=idx)
    return jax.device_get(jax.jit(play)(params, seen, key))


def embodiment_runs(env: Env, family: TaskFamily, tasks: Sequence[int]) -> list[list[int]]:
    """`tasks` split into runs of one embodiment each (one run for an ordinary env), in order."""
    group = family.embodiment()
    out = {}
    for i in tasks:
        out.setdefault(int(group[i]), []).append(int(i))
    return list(out.values())


@dataclasses.dataclass(frozen=True)
class Playback:
    """What was played: `trajectories[p][j]` is policy `populations[p]`'s `[K, ...]` trajectory
    (host numpy) of task `tasks[j]` of `family` under `env`; `returns` `[P, T, K]` their
    discounted returns (for a run's populations on its evaluation keys: what `gensp-eval`
    counts for those episodes)."""

    env: Env
    family: TaskFamily
    populations: tuple[str, ...]
    tasks: tuple[int, ...]
    episodes: int
    trajectories: tuple[tuple[Trajectory, ...], ...]
    returns: np.ndarray


def play_actors(env: Env, family: TaskFamily, actors: dict[str, Actor], tasks: Sequence[int], episodes: int,
                key, record: Callable[[Env], Callable] | None = None) -> Playback:
    """Play `episodes` episodes of each task `tasks` of `family` with each policy of `actors`
    (name -> `Actor`), task i's from `split(fold_in(key, i), episodes)` (`render_trajectories`);
    `record(env) -> (state -> what to keep)` for each embodiment's env (default: the whole
    state)."""
    rows = []
    for actor in actors.values():
        by_task = {}
        for run in embodiment_runs(env, family, tasks):
            traj = render_trajectories(env, actor, family, run, key, episodes, record)
            by_task.update({i: jax.tree.map(lambda x, j=j: x[j], traj) for j, i in enumerate(run)})
        rows.append(tuple(by_task[i] for i in tasks))
    returns = np.array([[np.asarray(t.discounted_return()) for t in row] for row in rows])
    return Playback(env, family, tuple(actors), tuple(int(i) for i in tasks), episodes, tuple(rows), returns)


def play(exp: Experiment, state, populations: Sequence[str], tasks: Sequence[int], episodes: int,
         split: str = "train", seed: int | None = None, record: Callable[[Env], Callable] | None = None) -> Playback:
    """`play_actors` of the restored population `state`'s `populations` on `split`'s tasks
    `tasks`, on the evaluation's episodes (`seed` defaults to the run's `eval.seed`)."""
    family = split_family(exp, split)
    state = jax.device_put(sharding.fully_addressable(state), jax.devices()[0])
    actors = {p: population_actor(exp, state, p, family) for p in populations}
    key = jax.random.PRNGKey(exp.cfg.eval.seed if seed is None else seed)
    return play_actors(exp.spec.env, family, actors, tasks, episodes, key, record)


# ----------------------------------------------------------------------------- physics views


class Pose(NamedTuple):
    """What a frame needs of a physics state: qpos `[nq]`, qvel `[nv]`, and the mocap bodies'
    mocap_pos `[nmocap, 3]`, mocap_quat `[nmocap, 4]` (empty where the state carries none)."""

    qpos: jax.Array
    qvel: jax.Array
    mocap_pos: jax.Array
    mocap_quat: jax.Array


def data_pose(data) -> Pose:
    return Pose(data.qpos, data.qvel, data.mocap_pos, data.mocap_quat)


@dataclasses.dataclass(frozen=True)
class PhysicsView:
    """How one embodiment's env is drawn: its host `mj_model`; `base`, the `mjx.Model` (host
    arrays) its tasks start from; `task_model(task) -> mjx.Model` (traceable); `pose(state) ->
    Pose` (traceable); `dt` seconds per env step; `markers(task) -> [M, 3]` world points to draw
    (task data outside the model: a reach target), or None."""

    mj_model: Any
    base: Any
    task_model: Callable
    pose: Callable
    dt: float
    markers: Callable | None = None


def physics_view(env: Env) -> PhysicsView | None:
    """The `PhysicsView` of a physics env (the smooth MJX families, a user's MJCF, brax and
    Playground envs, one embodiment of several), None for an env without a MuJoCo model."""
    if isinstance(env, PaddedEnv):
        return physics_view(env.inner)
    if isinstance(env, MJXEnv):
        markers = env.markers if isinstance(env, ReacherEnv) and env.target_in_task else None
        zeros = lambda n: jnp.zeros((0, n), jnp.float32)
        pose = lambda s: Pose(s.qpos, s.qvel, zeros(3), zeros(4))
        return PhysicsView(env.mj_model, env.model, env.model_for, pose, env.dt, markers)
    if isinstance(env, MJCFEnv):
        dt = float(env.mj_model.opt.timestep) * env.frame_skip
        return PhysicsView(env.mj_model, env.model, env.model_for, lambda s: data_pose(s.data), dt)
    if isinstance(env, BraxTaskEnv):
        base = getattr(env.brax_env, env.model_attr)
        brax = env.model_attr == "sys"  # a brax env (its System holds the MjModel), else a Playground env
        mj_model = base.mj_model if brax else env.brax_env.mj_model
        pose = (lambda s: data_pose(s.inner.pipeline_state)) if brax else (lambda s: data_pose(s.inner.data))
        task_model = lambda task: getattr(env.env_for(task), env.model_attr)
        return PhysicsView(mj_model, base, task_model, pose, float(env.brax_env.dt))
    return None


def pose_recorder(env: Env) -> Callable:
    """`state -> Pose` of a physics env (`play`'s `record`)."""
    return physics_view(env).pose


def family_views(env: Env) -> tuple[PhysicsView, ...] | None:
    """A `PhysicsView` per embodiment (one for an ordinary env), None if any has no model."""
    views = tuple(physics_view(m) for m in (env.members or (env,)))
    return None if any(v is None for v in views) else views


def changed_fields(view: PhysicsView, params) -> dict[str, np.ndarray]:
    """`{field: [T, ...]}`: the `mjx.Model` fields (those the host `MjModel` has, same shape) that
    differ from the base model in some of the tasks `params` (`[T]`-leading)."""
    models = jax.device_get(jax.jit(jax.vmap(view.task_model))(params))
    out = {}
    for f in dataclasses.fields(view.base):
        base = getattr(view.base, f.name)
        if not isinstance(base, np.ndarray) or np.shape(getattr(view.mj_model, f.name, None)) != base.shape:
            continue
        values = np.asarray(getattr(models, f.name))
        if not np.all(values == base[None]):
            out[f.name] = values
    return out


def task_models(view: PhysicsView, params) -> list:
    """A host `MjModel` per task of `params` (`[T]`-leading): a copy of the view's model with the
    fields the family changes written in (`changed_fields`), rods stretched (`stretch_rods`)."""
    fields = changed_fields(view, params)
    n = jax.tree.leaves(params)[0].shape[0]
    out = []
    for t in range(n):
        model = copy.copy(view.mj_model)
        for name, values in fields.items():
            getattr(model, name)[...] = values[t]
        stretch_rods(model, view.mj_model)
        out.append(model)
    return out


def geom_axis(quat: np.ndarray) -> np.ndarray:
    """`[3]` the local z axis of a geom frame with orientation `quat` (w, x, y, z), in its body's."""
    w, x, y, z = quat
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def stretch_rods(model, base) -> None:
    """A rod follows its body's centre of mass: a capsule or cylinder that in `base` is centred on
    its body's centre of mass, its axis along the centre's offset from the body frame, is
    stretched in `model` so that it stays centred on the (overridden) centre of mass, as a
    uniform rod of the new length: the pendulum, cart-pole and reacher families change a link's
    length through its inertial frame only (the physics needs nothing else). Other geoms, and
    rods whose body keeps its centre of mass, are left as they are."""
    import mujoco

    rods = (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER)
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        old, new = base.body_ipos[b], model.body_ipos[b]
        length = np.linalg.norm(old)
        if int(model.geom_type[g]) not in rods or length < 1e-9 or np.allclose(old, new):
            continue
        along = abs(float(geom_axis(base.geom_quat[g]) @ old)) / length
        scale = float(new @ old) / length**2
        if not (np.allclose(base.geom_pos[g], old, atol=1e-6) and along > 1 - 1e-6 and scale > 0
                and np.allclose(new, scale * old, atol=1e-6)):
            continue
        model.geom_pos[g] = new
        model.geom_size[g, 1] = base.geom_size[g, 1] * scale
        model.geom_rbound[g] = model.geom_size[g, 0] + model.geom_size[g, 1]


# ----------------------------------------------------------------------------- offscreen OpenGL


def gl_context_class():
    """The `GLContext` class of the offscreen OpenGL backend `MUJOCO_GL` names (egl when unset:
    the variable is then set, so that MuJoCo's own renderer agrees); one line where the backend
    is unknown or cannot be loaded."""
    backend = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not backend:
        backend = os.environ["MUJOCO_GL"] = DEFAULT_GL
    if backend not in GL_BACKENDS:
        raise ConfigError("MUJOCO_GL", f"unknown OpenGL backend {backend!r}; allowed: {', '.join(GL_BACKENDS)} "
                          "(osmesa renders in software anywhere)")
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            from mujoco.glfw import GLContext
    except Exception as e:  # noqa: BLE001 - a missing library surfaces as ImportError, OSError, AttributeError
        raise ConfigError("MUJOCO_GL", f"cannot load the {backend} OpenGL backend ({type(e).__name__}: {e}); "
                          "try MUJOCO_GL=osmesa (software) or egl") from None
    return GLContext


def gl_context(width: int, height: int):
    """A fresh offscreen OpenGL context (`gl_context_class`), current, that MuJoCo can draw with;
    one line where it cannot be made (no EGL device or library, no OSMesa, no display for
    glfw). The backend's own complaints on the way (warnings, a half-made context's teardown)
    are kept off stderr."""
    import mujoco

    backend = os.environ.get("MUJOCO_GL", "").strip().lower() or DEFAULT_GL
    cls = gl_context_class()
    with contextlib.redirect_stderr(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            context = cls(width, height)
            context.make_current()
            mujoco.MjrContext(mujoco.MjModel.from_xml_string("<mujoco/>"), 100).free()  # a probe
            return context
        except Exception as e:  # noqa: BLE001 - each backend fails its own way (RuntimeError, GLError, ...)
            why = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    others = " or ".join(f"MUJOCO_GL={b}" for b in ("egl", "osmesa") if b != backend)
    raise ConfigError("MUJOCO_GL", f"cannot open an offscreen OpenGL context with {backend} ({why}); try {others}")


def check_gl() -> None:
    """Open and close a small offscreen context: a machine that cannot render says so before
    anything is restored or compiled."""
    context = gl_context(16, 16)
    context.free()


class Offscreen:
    """An offscreen MuJoCo renderer of `width x height` images for models shaped like `mj_model`
    (the same meshes and textures: a family's tasks): one OpenGL context, MuJoCo's render
    context and a scene. Close it (`with Offscreen(...) as r:`): an EGL context left to the
    interpreter's teardown prints an error at exit."""

    def __init__(self, mj_model, width: int, height: int):
        import mujoco

        self.width, self.height = width, height
        self._gl = gl_context(width, height)
        self._context = None
        try:
            self._gl.make_current()
            self._context = mujoco.MjrContext(mj_model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
            mujoco.mjr_resizeOffscreen(width, height, self._context)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        except Exception:
            self.close()
            raise
        self.scene = mujoco.MjvScene(mj_model, maxgeom=2 * mj_model.ngeom + 100)
        self.option = mujoco.MjvOption()
        self.rect = mujoco.MjrRect(0, 0, width, height)
        self.background = background(height, width)

    def render(self, model, data, camera, decor=()) -> np.ndarray:
        """`[height, width, 3]` uint8 image of `data` (kinematics computed) under `camera`, with
        the `decor` spheres `(position [3], radius, rgba)` added, on a light background where
        nothing is drawn (the far plane)."""
        import mujoco

        self._gl.make_current()
        mujoco.mjv_updateScene(model, data, self.option, None, camera, mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        for pos, radius, rgba in decor:
            if self.scene.ngeom >= self.scene.maxgeom:
                break
            mujoco.mjv_initGeom(self.scene.geoms[self.scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE,
                                np.array([radius, 0, 0]), np.asarray(pos, np.float64), np.eye(3).ravel(),
                                np.asarray(rgba, np.float32))
            self.scene.ngeom += 1
        mujoco.mjr_render(self.rect, self.scene, self._context)
        pixels = np.empty((self.height, self.width, 3), np.uint8)
        depth = np.empty((self.height, self.width), np.float32)
        mujoco.mjr_readPixels(pixels, depth, self.rect, self._context)
        image = np.where((depth >= 1.0)[..., None], self.background, pixels)
        return np.ascontiguousarray(np.flipud(image))

    def close(self) -> None:
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self) -> "Offscreen":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def background(height: int, width: int) -> np.ndarray:
    """`[height, width, 3]` uint8: a light vertical gradient (rows bottom-up, as OpenGL reads)."""
    top, bottom = np.array(BACKGROUND_TOP), np.array(BACKGROUND_BOTTOM)
    rows = bottom + (top - bottom) * np.linspace(0.0, 1.0, height)[:, None]
    return np.broadcast_to(rows[:, None, :], (height, width, 3)).astype(np.uint8)


def is_bare(model) -> bool:
    """Whether a model says nothing of its looks (no lights, no materials): the shipped families'
    and plain user MJCF files, which `styled` and `joint_pins` dress; others are drawn as made."""
    return model.nlight == 0 and model.nmat == 0


def styled(model):
    """`model` (a copy: only its looks change) drawn legibly on a light background where it is
    bare (`is_bare`): geoms left at MuJoCo's default grey in one colour, a brighter headlight."""
    if is_bare(model):
        default = np.all(np.isclose(model.geom_rgba, [0.5, 0.5, 0.5, 1.0]), axis=1)
        model.geom_rgba[default] = ROBOT_RGBA
        model.vis.headlight.ambient[:] = 0.35
        model.vis.headlight.diffuse[:] = 0.65
    return model


def joint_pins(model, data) -> list:
    """Dark spheres at the hinges' anchors of a bare model (where a pendulum or an arm is
    pinned), a little wider than its widest rod: `Offscreen.render`'s decor."""
    import mujoco

    if not is_bare(model):
        return []
    rods = np.isin(model.geom_type, [mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER])
    radius = 1.6 * float(model.geom_size[rods, 0].max()) if rods.any() else 0.02 * max(float(model.stat.extent), 1e-3)
    hinges = np.flatnonzero(np.asarray(model.jnt_type) == mujoco.mjtJoint.mjJNT_HINGE)
    return [(data.xanchor[j].copy(), radius, PIN_RGBA) for j in hinges]


def font_size(height: int) -> int:
    """Caption font size (pixels) for a tile `height` pixels tall."""
    return max(9, round(height / 19))


def band_height(height: int) -> int:
    """Pixels of the caption band at the top of a tile: `TEXT_LINES` lines of `font_size`."""
    size = font_size(height)
    return TEXT_LINES * round(1.3 * size) + max(2, size // 3)


def has_caption(height: int) -> bool:
    """Whether a tile `height` pixels tall is captioned: where the band takes at most a quarter
    of it (from about 110 pixels up); smaller tiles show the robot only."""
    return 4 * band_height(height) <= height


@functools.lru_cache(maxsize=8)
def caption_font(size: int):
    """Pillow's scalable default font at `size` pixels (its fixed bitmap font where Pillow has no
    FreeType)."""
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):
        return ImageFont.load_default()


def overlay(image: np.ndarray, lines: Sequence[str]) -> np.ndarray:
    """`image` with `lines` written white on a translucent dark band across its top
    (`band_height` pixels, which a fitted camera keeps clear of the robot)."""
    height, size = image.shape[0], font_size(image.shape[0])
    font = caption_font(size)
    step = round(1.3 * size)
    canvas = Image.fromarray(image).convert("RGBA")
    layer = Image.new("RGBA", canvas.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(layer)
    draw.rectangle([0, 0, image.shape[1], band_height(height)], fill=(20, 24, 32, 140))
    for r, line in enumerate(lines):
        draw.text((max(3, step // 3), max(1, step // 6) + r * step), line, font=font, fill=(255, 255, 255, 255))
    return np.asarray(Image.alpha_composite(canvas, layer).convert("RGB"))


# ----------------------------------------------------------------------------- cameras


def camera_id(mj_model, camera: str) -> int:
    """The id of the model camera `camera` (a name or an index); one line listing them otherwise."""
    import mujoco

    names = [mj_model.camera(i).name or str(i) for i in range(mj_model.ncam)]
    i = int(camera) if camera.isdigit() else mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if not 0 <= i < mj_model.ncam:
        raise ConfigError("--camera", f"the model has no camera {camera!r}; allowed: auto"
                          + "".join(f", {n}" for n in names))
    return int(i)


def plane_normal(model, data) -> np.ndarray | None:
    """`[3]` the common axis of the hinge joints (world frame, `data` after kinematics) when the
    slide joints are all perpendicular to it and there is no free or ball joint: the normal of
    a planar robot's plane of motion; None otherwise."""
    import mujoco

    types = np.asarray(model.jnt_type)
    hinges = data.xaxis[types == mujoco.mjtJoint.mjJNT_HINGE]
    slides = data.xaxis[types == mujoco.mjtJoint.mjJNT_SLIDE]
    if not len(hinges) or np.any((types == mujoco.mjtJoint.mjJNT_FREE) | (types == mujoco.mjtJoint.mjJNT_BALL)):
        return None
    n = hinges[0] / np.linalg.norm(hinges[0])
    if np.all(np.abs(hinges @ n) > 0.999 * np.linalg.norm(hinges, axis=1)) and np.all(np.abs(slides @ n) < 1e-3):
        return n
    return None


def view_direction(normal: np.ndarray | None) -> np.ndarray:
    """The direction a fitted camera looks: along a planar robot's normal (from above for a
    horizontal plane; else with world x to the right), or else obliquely from above."""
    if normal is None:
        az, el = np.radians(135.0), np.radians(-25.0)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    d = normal if normal[2] < -0.5 or (abs(normal[2]) <= 0.5 and normal[1] >= 0) else -normal
    if abs(d[2]) <= 0.5 and abs(d[1]) < 1e-6:
        d = normal if normal[0] >= 0 else -normal
    return d / np.linalg.norm(d)


def fitted_camera(points: np.ndarray, pad: float, direction: np.ndarray, fovy: float, width: int, height: int,
                  top: int = 0):
    """A free `MjvCamera` looking along `direction` at the box of the world `points` `[P, 3]`
    (each widened by `pad`), near enough that it fills a `width x height` view (`fovy`
    degrees) below its `top` pixels."""
    import mujoco

    d = direction / np.linalg.norm(direction)
    right = np.cross(d, [0.0, 0.0, 1.0])
    right = right / np.linalg.norm(right) if np.linalg.norm(right) > 1e-6 else np.array([1.0, 0.0, 0.0])
    up = np.cross(right, d)
    lo, hi = points.min(0), points.max(0)
    span = lambda axis: float(np.ptp(points @ axis)) / 2 + pad
    half = 1.08 * max(span(up) * height / (height - top), span(right) * height / width)  # of the view, vertically
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (lo + hi) / 2 + up * half * top / height  # the box centred below the band
    cam.distance = half / math.tan(math.radians(fovy) / 2) + span(d)
    cam.azimuth = 90.0 if abs(d[2]) > 0.99 else math.degrees(math.atan2(d[1], d[0]))
    cam.elevation = float(np.clip(math.degrees(math.asin(np.clip(d[2], -1, 1))), -89.9, 89.9))
    return cam


def visible_extent(model, data) -> tuple[np.ndarray, float]:
    """(`[P, 3]` points spanning the shown geoms of the moving bodies (rods by both ends, the rest
    by their centres) and the hinges' anchors, the geoms' largest radius): what a fitted camera
    keeps in view."""
    import mujoco

    shown = (np.asarray(model.geom_bodyid) > 0) & (np.asarray(model.geom_group) < 3)
    rods = np.isin(model.geom_type, [mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER]) & shown
    axis = data.geom_xmat.reshape(-1, 3, 3)[:, :, 2] * model.geom_size[:, 1:2]
    pos = data.geom_xpos
    hinges = np.asarray(model.jnt_type) == mujoco.mjtJoint.mjJNT_HINGE
    points = np.concatenate([pos[shown], (pos + axis)[rods], (pos - axis)[rods], data.xanchor[hinges]])
    radius = np.where(rods, model.geom_size[:, 0], model.geom_rbound)[shown]
    return points, float(radius.max()) if radius.size else 0.0


# ----------------------------------------------------------------------------- frames


@dataclasses.dataclass(frozen=True)
class Tile:
    """One (population, task) tile: the task's host model (`task_models`, `styled`), the poses
    `[K, H + 1]`, the running discounted returns `[K, H + 1]`, whether the episode still runs
    `[K, H + 1]` (host numpy) and the task's marker points `[M, 3]`."""

    population: str
    task: int
    group: int
    model: Any
    poses: Pose
    running: np.ndarray
    alive: np.ndarray
    markers: np.ndarray


def state_alive(traj: Trajectory) -> np.ndarray:
    """`[..., H + 1]` whether the episode still runs at each recorded state (the last state
    counts as its step's start)."""
    alive = np.asarray(traj.alive)
    return np.concatenate([alive, alive[..., -1:]], axis=-1) > 0


def task_scenes(playback: Playback, views: Sequence[PhysicsView]) -> dict[int, tuple[Any, np.ndarray]]:
    """`{task: (styled host model, marker points [M, 3])}` of the played tasks, one program per
    embodiment for their models."""
    family = playback.family
    embodiment = family.embodiment()
    out = {}
    for run in embodiment_runs(playback.env, family, playback.tasks):
        view = views[int(embodiment[run[0]])]
        params = jax.tree.map(lambda x: np.asarray(x)[np.asarray(run)], family.params)
        for j, (i, model) in enumerate(zip(run, task_models(view, params))):
            task = jax.tree.map(lambda x: x[j], params)
            markers = np.zeros((0, 3)) if view.markers is None else np.asarray(view.markers(task), np.float64)
            out[i] = (styled(model), markers)
    return out


def build_tiles(playback: Playback, views: Sequence[PhysicsView]) -> list[list[Tile]]:
    """`[P][T]` tiles of a played physics family (populations down, tasks across)."""
    scenes = task_scenes(playback, views)
    embodiment = playback.family.embodiment()
    return [[Tile(name, i, int(embodiment[i]), scenes[i][0], traj.states, np.asarray(traj.running_return()),
                  state_alive(traj), scenes[i][1]) for i, traj in zip(playback.tasks, trajs)]
            for name, trajs in zip(playback.populations, playback.trajectories)]


def set_pose(model, data, pose: Pose, k: int, s: int) -> None:
    """Write pose `[k, s]` into `data` and compute what drawing it needs."""
    import mujoco

    data.qpos[:] = pose.qpos[k, s]
    data.qvel[:] = pose.qvel[k, s]
    if model.nmocap and np.shape(pose.mocap_pos)[-2] == model.nmocap:
        data.mocap_pos[:] = pose.mocap_pos[k, s]
        data.mocap_quat[:] = pose.mocap_quat[k, s]
    mujoco.mj_forward(model, data)


def group_camera(tiles: Sequence[Tile], camera: str, width: int, height: int, text: bool = True):
    """The camera of one embodiment's tiles: a model camera (`camera` a name or index), or
    (`auto`) one free camera fitted to every pose of every tile, so that all its tasks are
    drawn to one scale, looking square-on at a planar robot (`plane_normal`, `fitted_camera`),
    clear of the caption band (`text`)."""
    import mujoco

    model = tiles[0].model
    if camera != "auto":
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        cam.fixedcamid = camera_id(model, camera)
        return cam
    points, pad = [tile.markers for tile in tiles], 0.0
    for tile in tiles:
        data = mujoco.MjData(tile.model)
        for k, s in np.ndindex(tile.running.shape):
            set_pose(tile.model, data, tile.poses, k, s)
            p, r = visible_extent(tile.model, data)
            points.append(p)
            pad = max(pad, r)
    data = mujoco.MjData(model)
    set_pose(model, data, tiles[0].poses, 0, 0)
    direction = view_direction(plane_normal(model, data))
    points = np.concatenate(points + [np.zeros((0, 3))])
    points = points if len(points) else np.zeros((1, 3))
    return fitted_camera(points, pad + 0.05 * max(float(model.stat.extent), 1e-3), direction,
                         float(model.vis.global_.fovy), width, height, band_height(height) if text else 0)


def tile_text(tile: Tile, k: int, s: int, episodes: int, horizon: int) -> list[str]:
    """The caption's `TEXT_LINES` lines: population and task; step (and episode) and the
    discounted return so far."""
    episode = f"ep {k + 1}/{episodes}  " if episodes > 1 else ""
    ended = "" if tile.alive[k, s] else " (ended)"
    return [f"{tile.population}  task {tile.task}",
            f"{episode}t {s}/{horizon}{ended}  G {tile.running[k, s]:.2f}"]


def iter_frames(playback: Playback, views: Sequence[PhysicsView], width: int = 240, height: int = 240,
                camera: str = "auto", text: bool = True):
    """Yield the video's `frame_count(K, H)` frames, `[P height, T width, 3]` uint8 each: each
    episode's reset state, then the state after each of its steps, episode after episode. One
    offscreen renderer per embodiment, closed when the generator ends."""
    import mujoco

    rows = build_tiles(playback, views)
    horizon = rows[0][0].running.shape[1] - 1
    text = text and has_caption(height)
    groups = sorted({tile.group for tile in rows[0]})
    cameras = {g: group_camera([t for row in rows for t in row if t.group == g], camera, width, height, text)
               for g in groups}
    with contextlib.ExitStack() as stack:
        renderers = {}
        for tile in rows[0]:
            if tile.group not in renderers:
                renderers[tile.group] = stack.enter_context(Offscreen(tile.model, width, height))
        datas = [[mujoco.MjData(tile.model) for tile in row] for row in rows]
        for k in range(playback.episodes):
            for s in range(horizon + 1):
                grid = []
                for row, row_data in zip(rows, datas):
                    images = []
                    for tile, data in zip(row, row_data):
                        set_pose(tile.model, data, tile.poses, k, s)
                        decor = [(p, 0.03 * max(float(tile.model.stat.extent), 1e-3), MARKER_RGBA)
                                 for p in tile.markers] + joint_pins(tile.model, data)
                        image = renderers[tile.group].render(tile.model, data, cameras[tile.group], decor)
                        images.append(overlay(image, tile_text(tile, k, s, playback.episodes, horizon))
                                      if text else image)
                    grid.append(np.concatenate(images, axis=1))
                yield tile_borders(np.concatenate(grid, axis=0), width, height)


def tile_borders(frame: np.ndarray, width: int, height: int) -> np.ndarray:
    """`frame` with a one-pixel line where one tile meets the next (inside the later tile)."""
    frame[:, width::width] = BORDER_RGB
    frame[height::height, :] = BORDER_RGB
    return frame


def frame_count(episodes: int, horizon: int) -> int:
    """Frames of a video of `episodes` episodes of `horizon` steps: each episode's reset state and
    the state after each of its steps."""
    return episodes * (horizon + 1)


class Video(NamedTuple):
    """`frames` `[frame_count(K, H), P height, T width, 3]` uint8, `fps` (the env's control
    rate) and the `Playback` they show."""

    frames: np.ndarray
    fps: float
    playback: Playback


def render_frames(exp: Experiment, state, populations: Sequence[str] = ("generalist",),
                  tasks: Sequence[int] | None = None, episodes: int = 1, split: str = "train",
                  width: int = 240, height: int = 240, camera: str = "auto", seed: int | None = None,
                  text: bool = True) -> Video:
    """The `Video` of the restored population `state` of `exp` (a physics family): a tile per
    population (down) and task (across; default `default_tasks`), `episodes` evaluation
    episodes one after another. No file is written; mediapy is not needed."""
    views = check_renderable(exp, "video")
    populations, tasks = checked(exp, state, populations, tasks, split)
    playback = play(exp, state, populations, tasks, episodes, split, seed, record=pose_recorder)
    frames = np.stack(list(iter_frames(playback, views, width, height, camera, text)))
    return Video(frames, 1.0 / views[0].dt, playback)


# ----------------------------------------------------------------------------- linear families


def plot_linear(playback: Playback, optimal: Playback, optimal_J: np.ndarray):
    """A matplotlib figure: for each task a column of the state's n coordinates and the action's
    m against the step, each population solid (one line per episode, the first opaque) and the
    Riccati-optimal policy on the same episodes dashed; under each column the mean discounted
    return G of the episodes shown per policy, in the title the task's exact optimum J*. A bare
    `Figure` (no pyplot, no backend switched): `fig.savefig(path)`, or shown by a notebook."""
    import matplotlib
    from matplotlib.figure import Figure

    first = playback.trajectories[0][0]
    n, m = first.states.shape[-1], first.actions.shape[-1]
    cols = len(playback.tasks)
    fig = Figure(figsize=(3.6 * cols, 1.9 * (n + m) + 0.6))
    axes = fig.subplots(n + m, cols, squeeze=False, sharex=True)
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    policies = [(name, trajs, colors[p % len(colors)], "-") for p, (name, trajs) in
                enumerate(zip(playback.populations, playback.trajectories))]
    policies.append((optimal.populations[0], optimal.trajectories[0], "black", "--"))
    names, K = playback.family.descriptor_names, playback.episodes
    for j, i in enumerate(playback.tasks):
        raw = ", ".join(f"{k}={v:.3g}" for k, v in zip(names, np.asarray(playback.family.raw_descriptor[i])))
        axes[0, j].set_title(f"task {i} ({raw})\nJ* = {float(optimal_J[j]):.4g}", fontsize=9)
        for name, trajs, color, style in policies:
            traj = trajs[j]
            label = f"{name}: G = {float(np.mean(traj.discounted_return())):.4g}"
            for k in range(K):
                kw = dict(color=color, linestyle=style, linewidth=1.2, alpha=1.0 if k == 0 else 0.35)
                for d in range(n):
                    axes[d, j].plot(np.arange(traj.states.shape[1]), traj.states[k, :, d], **kw,
                                    label=label if (k == 0 and d == 0) else None)
                for d in range(m):
                    axes[n + d, j].step(np.arange(traj.actions.shape[1]), traj.actions[k, :, d], where="post", **kw)
        axes[-1, j].set_xlabel("step t")
        handles, labels = axes[0, j].get_legend_handles_labels()
        axes[-1, j].legend(handles, labels, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.32),
                           frameon=False, title=f"G: mean discounted return of the {K} episode{'s' * (K > 1)} shown",
                           title_fontsize=7)
    for d in range(n):
        axes[d, 0].set_ylabel(f"x[{d}]" if n > 1 else "x")
    for d in range(m):
        axes[n + d, 0].set_ylabel(f"u[{d}]" if m > 1 else "u")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def render_linear(exp: Experiment, state, populations: Sequence[str] = ("generalist",),
                  tasks: Sequence[int] | None = None, episodes: int = 1, split: str = "train",
                  seed: int | None = None):
    """(the `plot_linear` figure, the populations' `Playback`, the Riccati policy's `Playback`) of
    a linear family: each population and the Riccati-optimal policy on the same episodes
    (common random numbers: the same initial states and noise)."""
    check_renderable(exp, "plot")
    family = split_family(exp, split)
    populations, tasks = checked(exp, state, populations, tasks, split)
    playback = play(exp, state, populations, tasks, episodes, split, seed)
    key = jax.random.PRNGKey(exp.cfg.eval.seed if seed is None else seed)
    optimal = play_actors(exp.spec.env, family, {"Riccati-optimal": riccati_actor(exp.spec.env, family)}, tasks,
                          episodes, key)
    J = np.asarray(oracle_returns(exp.spec, family.take(np.asarray(tasks))))
    return plot_linear(playback, optimal, J), playback, optimal


# ----------------------------------------------------------------------------- checks and files


def render_kind(exp: Experiment) -> str:
    """`video` (every embodiment has a MuJoCo model), `plot` (a linear family), else a one-line
    `ConfigError`: there is nothing to render."""
    if family_views(exp.spec.env) is not None:
        return "video"
    if is_linear(exp.spec):
        return "plot"
    what = ("one-step episodes with a constant observation: there is no motion to show"
            if exp.spec.env.n_actions else "no MuJoCo model to draw and no linear dynamics to plot")
    raise ConfigError("run_dir", f"{exp.spec.name} has {what}; nothing to render (gensp-eval reports its "
                      "per-task returns)")


def check_renderable(exp: Experiment, kind: str):
    """The family's `PhysicsView`s (`kind` video) or None (plot), after checking it is that kind."""
    found = render_kind(exp)
    if found != kind:
        raise ConfigError("run_dir", f"{exp.spec.name} renders as a {found}, not a {kind}")
    return family_views(exp.spec.env) if kind == "video" else None


def default_tasks(family: TaskFamily, limit: int = 8) -> tuple[int, ...]:
    """The tasks shown when none are named: all of them, at most the first `limit`."""
    return tuple(range(min(family.n_tasks, limit)))


def parse_populations(text: str | Sequence[str]) -> tuple[str, ...]:
    """`generalist,specialists` (or a sequence of names) -> the names, checked and unrepeated."""
    names = [p.strip() for p in (text.split(",") if isinstance(text, str) else text)]
    for p in names:
        if p not in POPULATIONS:
            raise ConfigError("--population", f"unknown {p!r}; allowed: {', '.join(POPULATIONS)} (a comma list)")
    if not names or len(set(names)) != len(names):
        raise ConfigError("--population", f"name each population once, got {text!r}")
    return tuple(names)


def parse_tasks(text: str | Sequence[int] | None) -> tuple[int, ...] | None:
    """`0,3` (or a sequence of ints) -> the task indices (None: the default tasks)."""
    if text is None:
        return None
    parts = text.split(",") if isinstance(text, str) else list(text)
    try:
        tasks = tuple(int(str(p).strip()) for p in parts)
    except ValueError:
        raise ConfigError("--tasks", f"must be a comma list of task indices, e.g. 0,3; got {text!r}") from None
    if not tasks or len(set(tasks)) != len(tasks):
        raise ConfigError("--tasks", f"name each task once, got {text!r}")
    return tasks


def check_tasks(tasks: tuple[int, ...] | None, family: TaskFamily, split: str) -> tuple[int, ...]:
    tasks = default_tasks(family) if tasks is None else tasks
    bad = [i for i in tasks if not 0 <= i < family.n_tasks]
    if bad:
        raise ConfigError("--tasks", f"task {bad[0]} does not exist; the {split} split has tasks "
                          f"0-{family.n_tasks - 1}")
    return tasks


def check_populations(exp: Experiment, populations: tuple[str, ...]) -> None:
    """Refuse a population the run did not train (from its config: before any restore)."""
    for name, member in (("dr_generalist", exp.dr_generalist), ("hybrid", exp.hybrid)):
        if name in populations and member is None:
            raise ConfigError("--population", f"{exp.cfg.run_dir} trained no {name} (populations.{name} was false); "
                              "allowed: generalist, specialists")


def check_trained(exp: Experiment, state, populations: tuple[str, ...]) -> None:
    """Refuse the hybrid of a checkpoint taken before its heads' phase (they would play untrained)."""
    if "hybrid" in populations and not hybrid_trained(state):
        raise ConfigError("--population", f"hybrid: {exp.cfg.run_dir} is checkpointed before its hybrid's heads "
                          "trained (they train after trainer.updates); finish the run")


def checked(exp: Experiment, state, populations, tasks, split: str) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """(populations, tasks) as names and indices, checked against the run (`parse_populations`,
    `parse_tasks`, `check_tasks`, `check_populations`, `check_trained`; tasks default to
    `default_tasks`)."""
    populations = parse_populations(populations)
    check_populations(exp, populations)
    check_trained(exp, state, populations)
    return populations, check_tasks(parse_tasks(tasks), split_family(exp, split), split)


def check_size(field: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 16 <= value <= MAX_SIZE or value % 2:
        raise ConfigError(field, f"must be an even number of pixels in [16, {MAX_SIZE}], got {value!r}")
    return value


def check_out(out: str, kind: str) -> str:
    """`out` as an absolute path of the kind's format whose directory can be written."""
    allowed = VIDEO_FORMATS if kind == "video" else PLOT_FORMATS
    ext = os.path.splitext(out)[1].lower()
    if ext not in allowed:
        what = "a video" if kind == "video" else "a plot (a linear family's trajectories)"
        raise ConfigError("--out", f"{out!r}: this run renders as {what}; allowed: {', '.join(allowed)}")
    if os.path.isdir(out):
        raise ConfigError("--out", f"{out} is a directory; give a file name")
    check_writable(os.path.dirname(os.path.abspath(out)), "--out")
    return os.path.abspath(out)


def default_out(run_dir: str, populations: tuple[str, ...], split: str, kind: str) -> str:
    """`RUN_DIR/videos/<populations joined by ->[_heldout].mp4` (`.png` for a plot)."""
    name = "-".join(populations) + ("" if split == "train" else f"_{split}")
    return os.path.join(run_dir, "videos", name + (".mp4" if kind == "video" else ".png"))


def mediapy_module():
    """`mediapy`, pointed at imageio-ffmpeg's bundled ffmpeg binary; one line naming the `video`
    extra where either is missing."""
    try:
        import imageio_ffmpeg
        import mediapy
    except ImportError as e:
        raise ConfigError("--out", f"writing mp4 needs the video extra: {VIDEO_EXTRA} ({e})") from None
    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
    return mediapy


@contextlib.contextmanager
def staged(path: str):
    """A temporary path beside `path` (same extension: encoders pick the format by it) to write
    into; renamed onto `path` when the block succeeds, removed when it fails, as are the
    directories made for it."""
    head, name = os.path.split(path)
    stem, ext = os.path.splitext(name)
    with created_dirs(head):
        tmp = os.path.join(head, f".{stem}.{secrets.token_hex(4)}.tmp{ext}")
        try:
            yield tmp
            os.replace(tmp, path)
        finally:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def write_video(path: str, frames, fps: float) -> None:
    """Frames (`[F, H, W, 3]` uint8, or an iterable of them) as an mp4 (h264 through mediapy and
    ffmpeg) or a gif (Pillow, looping), atomically."""
    if path.lower().endswith(".gif"):
        images = [Image.fromarray(np.asarray(f)) for f in frames]
        with staged(path) as tmp:
            images[0].save(tmp, save_all=True, append_images=images[1:], duration=1000.0 / fps, loop=0)
        return
    mediapy = mediapy_module()
    frames = iter(frames)
    first = np.asarray(next(frames))
    with staged(path) as tmp:
        with mediapy.VideoWriter(tmp, shape=first.shape[:2], fps=fps) as writer:
            writer.add_image(first)
            for f in frames:
                writer.add_image(np.asarray(f))


def write_figure(path: str, fig) -> None:
    """A matplotlib figure as `path` (its format by the extension), atomically."""
    with staged(path) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight")


def render_run(run_dir: str, population: str | Sequence[str] = "generalist", tasks=None, episodes: int = 1,
               out: str | None = None, split: str = "train", width: int = 240, height: int = 240,
               camera: str = "auto", seed: int | None = None, compilation_cache: str | None = None) -> str:
    """`gensp-render`: play the newest checkpoint of `run_dir` and write the video (or, on a
    linear family, the trajectory plot) to `out` (default `default_out`); returns its path.
    `compilation_cache`: JAX's persistent compilation cache directory (a rerun skips the XLA
    compile of the rollout), or None. Everything that can refuse is checked before anything is
    restored, compiled or written, but for a hybrid not trained yet (checked on the restored
    state, before any compile or write)."""
    populations = parse_populations(population)
    task_list = parse_tasks(tasks)
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ConfigError("--episodes", f"must be an integer >= 1, got {episodes!r}")
    check_size("--width", width)
    check_size("--height", height)
    if split not in SPLITS:
        raise ConfigError("--split", f"unknown {split!r}; allowed: {', '.join(SPLITS)}")
    exp, config = load_experiment(run_dir)
    kind = render_kind(exp)
    path = check_out(out or default_out(run_dir, populations, split, kind), kind)
    task_list = check_tasks(task_list, split_family(exp, split), split)
    check_populations(exp, populations)
    if kind == "video":
        if path.lower().endswith(".mp4"):
            mediapy_module()
        if camera != "auto":
            for view in family_views(exp.spec.env):
                camera_id(view.mj_model, camera)
        check_gl()
    enable_compilation_cache(compilation_cache)
    state, _ = restore_state(exp, config)
    check_trained(exp, state, populations)
    if kind == "plot":
        fig, _, _ = render_linear(exp, state, populations, task_list, episodes, split, seed)
        write_figure(path, fig)
        return path
    views = family_views(exp.spec.env)
    playback = play(exp, state, populations, task_list, episodes, split, seed, record=pose_recorder)
    with contextlib.closing(iter_frames(playback, views, width, height, camera)) as frames:  # renderers closed
        write_video(path, frames, 1.0 / views[0].dt)
    return path


@guarded
def main(argv: list[str] | None = None) -> None:
    """`gensp-render RUN_DIR [--population P[,P...]] [--tasks 0,3] [--episodes K] [--out FILE]`:
    play the newest checkpoint's policies on the run's tasks (the evaluation's episodes) and
    write a video with a tile per population and task (MuJoCo families; mp4 or gif) or, on a
    linear family, a plot of the state and action trajectories against the Riccati-optimal
    ones (png, pdf or svg). Offscreen OpenGL backend: MUJOCO_GL (egl by default, osmesa)."""
    parser = ArgumentParser(prog="gensp-render", description=main.__doc__)
    parser.add_argument("run_dir")
    parser.add_argument("--population", default="generalist",
                        help=f"a comma list of {', '.join(POPULATIONS)} (default generalist)")
    parser.add_argument("--tasks", default=None, help="a comma list of task indices (default: the first 8)")
    parser.add_argument("--episodes", type=int, default=1, help="episodes per task, one after another (default 1)")
    parser.add_argument("--split", default="train", choices=SPLITS)
    parser.add_argument("--out", default=None, help="FILE.mp4 | .gif (a linear family: .png | .pdf | .svg); "
                        "default RUN_DIR/videos/<population>.mp4 (.png)")
    parser.add_argument("--width", type=int, default=240, help="pixels per tile (default 240)")
    parser.add_argument("--height", type=int, default=240, help="pixels per tile (default 240)")
    parser.add_argument("--camera", default="auto", help="auto (fitted to the motion) or a camera of the model")
    parser.add_argument("--seed", type=int, default=None, help="episode key (default: the run's eval.seed)")
    parser.add_argument("--compilation-cache", default=None, metavar="DIR",
                        help="JAX's persistent compilation cache (a rerun skips the compile); default none")
    args = parser.parse_args(argv)
    path = render_run(args.run_dir, args.population, args.tasks, args.episodes, args.out, args.split,
                      args.width, args.height, args.camera, args.seed, args.compilation_cache)
    print(f"wrote {path}")

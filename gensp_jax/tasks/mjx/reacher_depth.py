"""Planar k-link reacher (k = 2 or 3) that sees its target through a depth camera: the target is
drawn per episode and lives in the physics (two slide joints), not in the task.

Model (`assets/reacher{k}_depth.xml`): the reacher's arm (capsules of radius 0.08 m lying on a
ground plane), a target sphere on slide joints `target_x`, `target_y` and a camera `depth`
straight above the base that sees the whole reachable disc. qpos = [q (k arm angles), target_x,
target_y] `[k + 2]`, qvel likewise; the target joints have no actuator, damping or stiffness,
and gravity and contacts are off, so MJX integrates them at rest: the target stays where reset
put it (uniform angle, radius uniform in `target_radius` times the task's reach, the sum of its
link lengths). Per-task params: link lengths and masses (`ReacherDepthParams`, no target); the
model overrides also move and resize the link capsules to the task's lengths (centre at the
link's middle, half-length l / 2), so the image shows the arm as it is.

Observations (`observation`): `"depth"`: [cos q, sin q, q_dot (arm joints only, 3 k), planar
depth image / far (H W, row-major from the top-left pixel)], no target coordinates: the policy
must find the target in the image; `"target"`: [cos q, sin q, q_dot, tip - target] (3 k + 2),
the same task told the target (what perception costs). Rewards as the reacher: -|tip - target|
(smoothed at 0 by 1e-2) - 0.01 |ctrl|^2. Depth images by ray casting (`mjx.depth`), inside the
traced step, differentiable.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax.tasks.base import make_family, nearest_task
from gensp_jax.tasks.embodiment import EmbodimentEnv, PaddedEnv
from gensp_jax.tasks.instructions import instruction_set
from gensp_jax.tasks.linear import FamilySpec
from gensp_jax.tasks.mjx.base import (
    PhysState, as_float32, device_arrays, explicit_tasks, load_mj_model, physics_spec, sample_tasks, uniform,
)
from gensp_jax.tasks.mjx.depth import camera_index, check_ray_geoms, depth_image, posed_data
from gensp_jax.tasks.mjx.reacher import ReacherEnv, check_reacher_ranges, fingertip

OBSERVATIONS = ("depth", "target")
# Allowed image width and height, pixels. From 16 rows the target sphere always covers a pixel
# centre (the assets' comments; at 8x8 it is missed in ~45% of episodes, at 12x12 in ~2.5%); the
# camera's fovy is vertical, so a width below the height would crop the reachable disc.
IMAGE_SIZES = (16, 64)
MAX_LINK = 1.0  # m: the camera of reacher{k}_depth.xml sees the reach of k links of at most this length


@struct.dataclass
class ReacherDepthParams:
    """One task (or `[N]`): link lengths `[k]` m and masses `[k]` kg (the target is drawn per
    episode, into qpos). In a family of several arms both are zero-padded to the longest arm; a
    k-link env reads its first k."""

    lengths: jax.Array
    masses: jax.Array


def geom_index(mj_model, name: str) -> int:
    i = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)
    if i < 0:
        raise ValueError(f"model has no geom {name!r}")
    return int(i)


def draw_target(key, reach, radius_range: tuple[float, float]) -> jax.Array:
    """`[2]` m: a target at a uniform angle and a radius uniform in `radius_range` x `reach` (m)."""
    key_r, key_a = jax.random.split(key)
    radius = reach * uniform(key_r, radius_range[0], radius_range[1])
    angle = uniform(key_a, -jnp.pi, jnp.pi)
    return jnp.stack([radius * jnp.cos(angle), radius * jnp.sin(angle)])


def depth_far(mj_model) -> float:
    """The depth image's far distance (m): the model's custom numeric `depth_far`."""
    return float(mj_model.numeric("depth_far").data[0])


@dataclasses.dataclass(frozen=True, eq=False)
class ReacherDepthEnv(ReacherEnv):
    """The k-link reacher with its target in qpos `[k:k+2]` and a depth camera (module docstring).
    Static fields beyond the reacher's: `observation` ("depth" | "target"), image `width`,
    `height` (pixels), `far` (m), `target_radius` (fractions of the reach) and `camera` (name)."""

    xml: str = "reacher2_depth.xml"
    obs_dim: int = 6 + 16 * 16
    observation: str = "depth"
    width: int = 16
    height: int = 16
    far: float = 3.0
    target_radius: tuple[float, float] = (0.3, 0.85)
    camera: str = "depth"
    target_in_task = False  # the target is a body of the model (its slide joints in qpos): drawn as it is

    @functools.cached_property
    def camera_id(self) -> int:
        return camera_index(self.mj_model, self.camera)

    @functools.cached_property
    def link_geoms(self) -> tuple[int, ...]:
        return tuple(geom_index(self.mj_model, f"link{j}") for j in range(self.n_links))

    def overrides(self, task: ReacherDepthParams):
        """The reacher's (bodies, inertias, tip site) and each link's capsule geom: centre at
        (l / 2, 0, z), half-length l / 2, bounding radius and box to match."""
        fields = super().overrides(task)
        m = self.model
        pos, size, rbound, aabb = (jnp.asarray(x) for x in (m.geom_pos, m.geom_size, m.geom_rbound, m.geom_aabb))
        for j, g in enumerate(self.link_geoms):
            half, radius = 0.5 * task.lengths[j], float(m.geom_size[g, 0])
            pos = pos.at[g].set(jnp.stack([half, 0.0, float(m.geom_pos[g, 2])]))
            size = size.at[g].set(jnp.stack([radius, half, 0.0]))
            rbound = rbound.at[g].set(half + radius)
            aabb = aabb.at[g, 5].set(half + radius)
        return {**fields, "geom_pos": pos, "geom_size": size, "geom_rbound": rbound, "geom_aabb": aabb}

    def init_qpos_qvel(self, key, task: ReacherDepthParams):
        """The reacher's small random arm state, then the target drawn for this episode (at rest)."""
        key_arm, key_target = jax.random.split(key)
        q, qd = super().init_qpos_qvel(key_arm, task)
        target = draw_target(key_target, jnp.sum(task.lengths[: self.n_links]), self.target_radius)
        return jnp.concatenate([q, target]), jnp.concatenate([qd, jnp.zeros(2)])

    def target(self, state: PhysState) -> jax.Array:
        """`[2]` m: the target's position (its slide joints' qpos)."""
        return state.qpos[self.n_links: self.n_links + 2]

    def tip_to_target(self, task, state: PhysState) -> jax.Array:
        """`[2]` m: fingertip minus target."""
        k = self.n_links
        return fingertip(state.qpos[:k], task.lengths[:k]) - self.target(state)

    def reward(self, task, state: PhysState, ctrl):
        d = self.tip_to_target(task, state)
        terms = {"distance": -jnp.sqrt(jnp.sum(d**2) + 1e-4), "effort": -0.01 * jnp.sum(ctrl**2)}
        return sum(terms.values()), terms

    def depth(self, task, state: PhysState) -> jax.Array:
        """`[H, W, 1]` planar depth image (m, in [0, far]) of the task's model at `state.qpos`."""
        model = self.model_for(task)
        data = posed_data(model, device_arrays(self.template), state.qpos)
        return depth_image(model, data, self.camera_id, self.width, self.height, self.far)

    def observe(self, task, state: PhysState):
        k = self.n_links
        q, qd = state.qpos[:k], state.qvel[:k]
        if self.observation == "target":
            tail = self.tip_to_target(task, state)
        else:
            tail = self.depth(task, state).reshape(-1) / self.far
        return jnp.concatenate([jnp.cos(q), jnp.sin(q), qd, tail])


def tail_dim(observation: str, width: int, height: int) -> int:
    """Size of the observation after the 3 k joint features: the image's H W, or 2."""
    return width * height if observation == "depth" else 2


def reacher_depth_env(n_links: int, observation: str, width: int, height: int, target_radius,
                      horizon: int, gamma: float, frame_skip: int) -> ReacherDepthEnv:
    xml = f"reacher{n_links}_depth.xml"
    check_ray_geoms(load_mj_model(xml))  # once on the host model: the step's overrides trace geom_rgba
    return ReacherDepthEnv(n_links=n_links, xml=xml, obs_dim=3 * n_links + tail_dim(observation, width, height),
                           act_dim=n_links, horizon=int(horizon), discount=float(gamma), frame_skip=int(frame_skip),
                           observation=observation, width=int(width), height=int(height),
                           far=depth_far(load_mj_model(xml)), target_radius=tuple(target_radius))


def depth_obs_index(k: int, k_max: int, n_tail: int) -> tuple[int, ...]:
    """Slots of a k-link observation [cos q, sin q, q_dot, tail (n_tail)] in the common k_max-link
    one: joint j's features in the same slots for every arm, then the tail (image or target)."""
    joints = lambda block: [block * k_max + j for j in range(k)]
    return tuple(joints(0) + joints(1) + joints(2) + [3 * k_max + i for i in range(n_tail)])


def obs_layout(k_max: int, observation: str, width: int, height: int) -> tuple:
    """`FamilySpec.obs_layout`: the joint features, then the image `(H, W, 1)` or the target `(2,)`."""
    tail = ("depth", (height, width, 1)) if observation == "depth" else ("target", (2,))
    return (("joints", (3 * k_max,)), tail)


def depth_names(k: int) -> tuple[str, ...]:
    return tuple(f"length{j}" for j in range(k)) + tuple(f"mass{j}" for j in range(k))


def depth_params(k: int):
    def params(raw) -> ReacherDepthParams:
        raw = as_float32(raw)
        return ReacherDepthParams(lengths=raw[:, :k], masses=raw[:, k:2 * k])
    return params


def check_links(links) -> tuple[int, ...]:
    if not isinstance(links, (list, tuple)) or not links:
        raise ConfigError("family.links", f"must be a list of arms from 2, 3; got {links!r}")
    arms = tuple(int(k) for k in links)
    if len(set(arms)) != len(arms) or any(k not in (2, 3) for k in arms) or list(arms) != list(links):
        raise ConfigError("family.links", f"need distinct arms from 2, 3; got {list(links)!r}")
    return arms


def check_image(observation, width, height) -> None:
    if observation not in OBSERVATIONS:
        raise ConfigError("family.observation", f"{observation!r}; allowed: {', '.join(OBSERVATIONS)}")
    lo, hi = IMAGE_SIZES
    for field, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
            raise ConfigError(f"family.{field}", f"must be an integer number of pixels in [{lo}, {hi}], got {v!r}")
    if width < height:
        raise ConfigError("family.width", f"must be >= family.height={height} (the camera's field of view is "
                          f"vertical: a narrower image crops the reachable disc), got {width!r}")


def check_lengths(lengths) -> None:
    if lengths[1] > MAX_LINK:
        raise ConfigError("family.lengths", f"links of at most {MAX_LINK} m (the depth camera sees the reach of "
                          f"k such links), got {list(lengths)!r}")


def multi_raw(links, k_max, lengths, masses, n_per: int, seed: int) -> np.ndarray:
    """`[G n_per, 1 + 2 k_max]` rows [n_links, lengths, masses (zero-padded to k_max)] of n_per
    tasks per arm, ordered by arm."""
    rows = []
    for k in links:
        raw = sample_tasks([lengths] * k + [masses] * k, n_per, seed + 97 * k)
        pad = np.zeros((n_per, k_max - k))
        rows.append(np.concatenate([np.full((n_per, 1), k), raw[:, :k], pad, raw[:, k:], pad], 1))
    return np.concatenate(rows)


def multi_spec(links, lengths, masses, target_radius, observation, width, height, horizon, gamma, frame_skip,
               n_tasks, seed, n_heldout) -> FamilySpec:
    """Several arms in the common spaces of the longest (as `reacher.reacher_multi`): observation
    `[3 k_max + tail]` (joint j's features in the same slots for every arm, the same image or
    target after them), action `[k_max]`; descriptor [n_links, lengths, masses (zero-padded)]."""
    for field, n in (("n_tasks", n_tasks), ("n_heldout", n_heldout)):
        if n % len(links):
            raise ConfigError(f"family.{field}", f"{n} does not split evenly over the {len(links)} arms {list(links)}")
    k_max, n_tail = max(links), tail_dim(observation, width, height)
    members = tuple(PaddedEnv(reacher_depth_env(k, observation, width, height, target_radius, horizon, gamma,
                                                frame_skip),
                              obs_dim=3 * k_max + n_tail, act_dim=k_max, obs_index=depth_obs_index(k, k_max, n_tail),
                              name=f"reacher{k}_depth") for k in links)
    env = EmbodimentEnv(members)
    names = ("n_links",) + depth_names(k_max)

    def params(raw):
        raw = as_float32(raw)
        return ReacherDepthParams(lengths=raw[:, 1:1 + k_max], masses=raw[:, 1 + k_max:1 + 2 * k_max])

    def family(raw, reference, ids, n_per):
        arm = np.repeat(np.arange(len(links)), n_per)
        return make_family(params(raw), raw, reference, ids, names).replace(
            groups=(n_per,) * len(links), obs_mask=np.stack([members[g].obs_mask for g in arm]),
            act_mask=np.stack([members[g].act_mask for g in arm]))

    n_train, n_held = n_tasks // len(links), n_heldout // len(links)
    train_raw = multi_raw(links, k_max, lengths, masses, n_train, seed)
    held_raw = multi_raw(links, k_max, lengths, masses, n_held, seed + 1)
    held_ids = np.concatenate([g * n_train + nearest_task(held_raw[g * n_held:(g + 1) * n_held],
                                                          train_raw[g * n_train:(g + 1) * n_train])
                               for g in range(len(links))])
    return FamilySpec("reacher_depth", env, family(train_raw, train_raw, np.arange(n_tasks), n_train),
                      family(held_raw, train_raw, held_ids, n_held))


def single_spec(k, lengths, masses, target_radius, observation, width, height, horizon, gamma, frame_skip,
                n_tasks, seed, tasks, heldout_tasks, n_heldout) -> FamilySpec:
    """One k-link arm: descriptor [lengths, masses] (2 k), `sample_task` uniform over the ranges."""
    env = reacher_depth_env(k, observation, width, height, target_radius, horizon, gamma, frame_skip)
    ranges = [lengths] * k + [masses] * k
    train = sample_tasks(ranges, n_tasks, seed) if tasks is None else explicit_tasks("tasks", tasks, 2 * k)
    held = (sample_tasks(ranges, n_heldout, seed + 1) if heldout_tasks is None
            else explicit_tasks("heldout_tasks", heldout_tasks, 2 * k))
    for field, raw in (("tasks", train), ("heldout_tasks", held)):
        if np.any(raw <= 0) or np.any(raw[:, :k] > MAX_LINK):
            raise ConfigError(f"family.{field}", f"lengths in (0, {MAX_LINK}] m and masses > 0, got {raw.tolist()!r}")
    return physics_spec("reacher_depth", env, depth_params(k), depth_names(k), train, held, sample_ranges=ranges)


def reacher_depth(
    n_tasks: int = 8, links: tuple = (2,), lengths: tuple = (0.6, 1.0), masses: tuple = (0.5, 1.5),
    target_radius: tuple = (0.3, 0.85), observation: str = "depth", width: int = 16, height: int = 16,
    horizon: int = 50, gamma: float = 0.99, frame_skip: int = 4, seed: int = 0, tasks=None, heldout_tasks=None,
    n_heldout: int = 8,
) -> FamilySpec:
    """N reachers that see their target in a depth image (`observation="depth"`) or are told it
    (`"target"`): lengths and masses per link uniform in the ranges (links of at most 1 m: the
    camera's view), a target per EPISODE at a radius uniform in `target_radius` x the reach.
    One arm (`links=(2,)` or `(3,)`): descriptor [lengths, masses], `tasks` / `heldout_tasks`
    rows of those 2 k numbers override the draws. Several arms (`links=(2, 3)`): N / len(links)
    tasks per arm in common padded spaces (`reacher.reacher_multi`'s layout), descriptor
    [n_links, lengths, masses (zero-padded)], no explicit tasks. Images are `height x width`
    pixels (16..64, width >= height); `obs_layout` names the joint features and the image (or target)."""
    arms = check_links(links)
    check_image(observation, width, height)
    lengths, masses, target_radius = check_reacher_ranges(lengths, masses, target_radius)
    check_lengths(lengths)
    common = (lengths, masses, target_radius, observation, width, height, horizon, gamma, frame_skip)
    if len(arms) == 1:
        spec = single_spec(arms[0], *common, n_tasks, seed, tasks, heldout_tasks, n_heldout)
    else:
        for field, value in (("tasks", tasks), ("heldout_tasks", heldout_tasks)):
            if value is not None:
                raise ConfigError(f"family.{field}", f"explicit tasks need one arm (links of one entry), "
                                  f"got links={list(arms)!r}")
        spec = multi_spec(arms, *common, n_tasks, seed, n_heldout)
    spec = dataclasses.replace(spec, obs_layout=obs_layout(max(arms), observation, width, height))
    return dataclasses.replace(spec, instructions=reacher_instructions(spec, arms, lengths, masses))


# ----------------------------------------------------------------------------- instructions

# Each task in words (`tasks.instructions`): its arm, the first link's length and the mean link
# length ("reach") in thirds of the `lengths` range, the mean link mass in thirds of `masses`.
# Task i reads TEMPLATES[i % 2]; held-out instructions are the held-out tasks' (new combinations
# of known words) and every training task's paraphrase: PARAPHRASES[0] reorders the training
# templates' words, [1] adds words no training sentence has (their embeddings never trained).
TEMPLATES = (
    "reach the target with the {weight} {arm} arm of {reach} reach and a {upper} upper link",
    "move the tip of the {weight} {arm} arm with a {upper} upper link and {reach} reach to the target",
)
PARAPHRASES = (
    "with a {upper} upper link and {reach} reach move the {weight} {arm} arm to the target",
    "touch the target using the {arm} arm that is {weight} with {reach} reach and a {upper} upper link",
)
SIZE_WORDS = ("short", "medium", "long")
WEIGHT_WORDS = ("light", "moderate", "heavy")
ARM_WORDS = {2: "two-link", 3: "three-link"}


def third(value: float, bounds: tuple[float, float], words: tuple[str, str, str]) -> str:
    """The word of the third of `bounds` that `value` falls in."""
    lo, hi = bounds
    frac = 0.0 if hi <= lo else (value - lo) / (hi - lo)
    return words[int(np.clip(np.floor(3 * frac), 0, 2))]


def reacher_instructions(spec: FamilySpec, arms, lengths, masses):
    """The family's `InstructionSet` from its raw task rows ([lengths, masses] of one arm, or
    [n_links, lengths, masses] zero-padded for several)."""
    multi = len(arms) > 1

    def words_of(raw):
        k = int(raw[0]) if multi else arms[0]
        row = raw[1:] if multi else raw
        k_max = max(arms) if multi else k
        ls, ms = row[:k], row[k_max:k_max + k]
        return {"arm": ARM_WORDS[k], "upper": third(ls[0], lengths, SIZE_WORDS),
                "reach": third(float(np.mean(ls)), lengths, SIZE_WORDS),
                "weight": third(float(np.mean(ms)), masses, WEIGHT_WORDS)}

    slots = {"arm": tuple(ARM_WORDS[k] for k in arms), "upper": SIZE_WORDS, "reach": SIZE_WORDS,
             "weight": WEIGHT_WORDS}
    train_raw, held_raw = np.asarray(spec.train.raw_descriptor), np.asarray(spec.heldout.raw_descriptor)
    copies = np.arange(len(train_raw))
    rows = np.concatenate([held_raw, train_raw[copies]])
    mask = np.arange(len(rows)) >= len(held_raw)
    instr = instruction_set(TEMPLATES, PARAPHRASES, slots, words_of, train_raw, rows, paraphrased=mask)
    return dataclasses.replace(instr, heldout=instr.heldout[:len(held_raw)], paraphrased=tuple(int(i) for i in copies),
                               paraphrases=instr.heldout[len(held_raw):])

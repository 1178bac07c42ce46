"""MJX task-family base: one MuJoCo model, per-task `mjx.Model` field overrides, pure steps.

A physics family is an `MJXEnv` (static: the MJCF file, frame skip, horizon, the model built
once) plus a `TaskFamily` whose params are the varied physical quantities. `MJXEnv.step` builds
the task's model from the params INSIDE the traced step (`model_for(task)`: the base model with
the family's `overrides(task)` written into its fields), so `jax.vmap` over tasks and episodes
batches exactly the overridden fields and nothing else; no env object is mutated while tracing.

The carried state is small (`PhysState`: qpos, qvel, alive): the rest of `mjx.Data` is rebuilt
from a constant template each step. That holds for the smooth families (no contacts, so no
solver warm start to carry); contact-rich envs go through `brax_adapter.py`, which carries
brax's full pipeline state. Actions are squashed `ctrl = tanh(action)` into the actuators'
[-1, 1] control range (the actuator gear sets the torque), so a Gaussian policy's samples and a
differentiable rollout's gradients both stay meaningful at the limits.

Episodes terminate when the state turns non-finite: the last finite state is kept (absorbing),
the reward is 0 from then on and `done` stays True.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax.tasks.base import Env, make_family, nearest_task
from gensp_jax.tasks.linear import FamilySpec

ASSETS = os.path.join(os.path.dirname(__file__), "assets")


def mjx_module():
    """`mujoco.mjx`, imported on use (its import prints a line about the optional warp backend
    to stdout; keep it out of our output)."""
    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    return mjx


@functools.lru_cache(maxsize=None)
def load_mj_model(xml_name: str):
    """The compiled `mujoco.MjModel` of a shipped MJCF file (`assets/<xml_name>`), built once."""
    import mujoco

    path = os.path.join(ASSETS, xml_name)
    if not os.path.exists(path):
        raise ConfigError("family.xml", f"no shipped model {xml_name!r}; "
                         f"allowed: {', '.join(sorted(os.listdir(ASSETS)))}")
    return mujoco.MjModel.from_xml_path(path)


def host_arrays(tree):
    """`tree` with its jax arrays copied to host numpy arrays (other leaves kept)."""
    return jax.tree.map(lambda x: np.asarray(x) if isinstance(x, jax.Array) else x, tree)


def device_arrays(tree):
    """`tree` with its numpy arrays as jax arrays: called inside the traced step, so the host
    constants of `host_arrays` become in-program constants that MJX may index with tracers."""
    return jax.tree.map(lambda x: jnp.asarray(x) if isinstance(x, np.ndarray) else x, tree)


def body_id(mj_model, name: str) -> int:
    import mujoco

    i = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
    if i < 0:
        raise ValueError(f"model {mj_model.names[:40]!r} has no body {name!r}")
    return int(i)


def subtree_mass(body_mass: jax.Array, parent: np.ndarray) -> jax.Array:
    """`[nbody]` mass of each body's subtree (MuJoCo orders parents before children)."""
    sub = body_mass
    for b in range(len(parent) - 1, 0, -1):
        sub = sub.at[parent[b]].add(sub[b])
    return sub


def rod_inertia(mass, length, radius: float = 0.02) -> jax.Array:
    """`[3]` principal inertia of a thin uniform rod along its local z axis (about its centre)."""
    transverse = mass * length**2 / 12.0
    return jnp.stack([transverse, transverse, 0.5 * mass * radius**2])


@struct.dataclass
class PhysState:
    """One episode's state: qpos `[nq]`, qvel `[nv]`, alive `[]` (False once non-finite)."""

    qpos: jax.Array
    qvel: jax.Array
    alive: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class MJXEnv(Env):
    """Base of the smooth MJX families (subclasses: pendulum, cart-pole, reacher).

    Static fields: the MJCF file, `frame_skip` physics steps per env step, and the Env facts.
    Subclasses define `overrides(task) -> {mjx.Model field: value}`, `init_qpos_qvel(key, task)`,
    `reward(task, state, ctrl) -> (reward [], terms dict)` and `observe(task, state)`.
    Hashed by identity (jit's static arguments): build an env once per family. Continuous
    actions, one embodiment, no closed-form optimum (`Env`'s defaults).
    """

    xml: str
    obs_dim: int
    act_dim: int
    horizon: int
    discount: float
    frame_skip: int = 1

    @functools.cached_property
    def mj_model(self):
        return load_mj_model(self.xml)

    @functools.cached_property
    def model(self):
        """The base `mjx.Model`, its arrays as host numpy: traced steps embed them as literal
        constants (jax arrays closed over would become hidden arguments of every compiled
        program, which ahead-of-time compiled chunks refuse)."""
        with jax.ensure_compile_time_eval():  # first use may be inside a trace
            return host_arrays(mjx_module().put_model(self.mj_model))

    @functools.cached_property
    def template(self):
        """A `mjx.Data` of the base model; each step writes qpos, qvel and ctrl into it."""
        with jax.ensure_compile_time_eval():
            return host_arrays(mjx_module().make_data(self.mj_model))

    @property
    def dt(self) -> float:
        """Seconds per env step."""
        return float(self.mj_model.opt.timestep) * self.frame_skip

    # --- family hooks -------------------------------------------------------------------
    def overrides(self, task) -> dict[str, jax.Array]:
        raise NotImplementedError

    def init_qpos_qvel(self, key, task) -> tuple[jax.Array, jax.Array]:
        raise NotImplementedError

    def reward(self, task, state: PhysState, ctrl: jax.Array) -> tuple[jax.Array, dict]:
        raise NotImplementedError

    def observe(self, task, state: PhysState) -> jax.Array:
        raise NotImplementedError

    # --- the Env contract ----------------------------------------------------------------
    def model_for(self, task):
        """The task's `mjx.Model`: base fields replaced by `overrides(task)`; subtree masses are
        recomputed when body masses change (brax's domain randomization leaves them stale)."""
        fields = {k: jnp.asarray(v) for k, v in self.overrides(task).items()}
        if "body_mass" in fields:
            fields["body_subtreemass"] = subtree_mass(fields["body_mass"], self.mj_model.body_parentid)
        return device_arrays(self.model).replace(**fields)

    def reset(self, key, task) -> PhysState:
        qpos, qvel = self.init_qpos_qvel(key, task)
        return PhysState(qpos=qpos, qvel=qvel, alive=jnp.ones((), bool))

    def physics(self, model, state: PhysState, ctrl: jax.Array):
        """`frame_skip` MJX steps from (qpos, qvel) under `ctrl` -> (qpos, qvel)."""
        mjx = mjx_module()
        data = device_arrays(self.template).replace(qpos=state.qpos, qvel=state.qvel, ctrl=ctrl)
        data = jax.lax.fori_loop(0, self.frame_skip, lambda _, d: mjx.step(model, d), data)
        return data.qpos, data.qvel

    def step(self, key, task, state: PhysState, action):
        del key  # the smooth families' dynamics are deterministic
        ctrl = jnp.tanh(action)
        qpos, qvel = self.physics(self.model_for(task), state, ctrl)
        finite = jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))
        alive = state.alive & finite
        keep = lambda new, old: jnp.where(alive, new, old)
        nxt = PhysState(qpos=keep(qpos, state.qpos), qvel=keep(qvel, state.qvel), alive=alive)
        reward, _ = self.reward(task, nxt, ctrl)
        return nxt, jnp.where(alive, reward, 0.0), ~alive


def uniform(key, low, high, shape=()) -> jax.Array:
    return jax.random.uniform(key, shape, minval=low, maxval=high)



def check_range(field: str, values, positive: bool = True) -> tuple[float, float]:
    """A `[low, high]` config range, validated (one line naming the field)."""
    if not isinstance(values, (list, tuple)) or len(values) != 2:
        raise ConfigError(f"family.{field}", f"must be a [low, high] list, got {values!r}")
    lo, hi = float(values[0]), float(values[1])
    if not lo <= hi or (positive and lo <= 0) or (not positive and lo < 0):
        bound = "0 < low <= high" if positive else "0 <= low <= high"
        raise ConfigError(f"family.{field}", f"need {bound}, got {list(values)!r}")
    return lo, hi


def sample_tasks(ranges, n: int, seed: int) -> np.ndarray:
    """`[n, C]` task parameters drawn uniformly from the `C` ranges `[(low, high)]` (host numpy,
    seeded: the same config gives the same family)."""
    rng = np.random.default_rng(seed)
    lo = np.array([r[0] for r in ranges])
    hi = np.array([r[1] for r in ranges])
    return lo + (hi - lo) * rng.uniform(size=(n, len(ranges)))


def explicit_tasks(field: str, rows, n_cols: int) -> np.ndarray:
    """`[M, C]` from a config list of M rows of C numbers."""
    arr = np.asarray(rows, np.float64)
    if arr.ndim != 2 or arr.shape[1] != n_cols or arr.shape[0] == 0:
        raise ConfigError(f"family.{field}", f"must be a list of rows of {n_cols} numbers, got shape {arr.shape}")
    return arr


def as_float32(raw):
    """`raw` as float32: a jax array stays one (a traced task draw), anything else is numpy."""
    return raw.astype(jnp.float32) if isinstance(raw, jax.Array) else np.asarray(raw, np.float32)


def uniform_task_sampler(params_fn, train_raw, ranges=None):
    """`sample(key) -> one task's params`, its raw parameters uniform over `ranges` (`[(low,
    high)]` per column, the family's declared task ranges) or else over the box the training
    tasks `train_raw [N, C]` span (each column from its min to its max): the task distribution
    a domain-randomization generalist trains on. `params_fn` must take a jax array too."""
    if ranges is None:
        lo, hi = (np.asarray(f(np.asarray(train_raw), axis=0), np.float32) for f in (np.min, np.max))
    else:
        lo, hi = (np.asarray([r[k] for r in ranges], np.float32).reshape(-1) for k in (0, 1))

    def sample(key):
        raw = jax.random.uniform(key, (1, lo.shape[0]), jnp.float32, lo, hi)
        return jax.tree.map(lambda x: x[0], params_fn(raw))

    return sample


def physics_spec(name: str, env, params_fn, names, train_raw, heldout_raw, sample_ranges=None):
    """`FamilySpec` from raw task parameters `[N, C]` / `[M, C]` (descriptor = the raw
    parameters, standardized with the training tasks' statistics) and `params_fn(raw) ->
    params pytree [M, ...]` (numpy or jax arrays in, the same out). Held-out tasks carry the
    index of their nearest training task; `sample_task` draws uniformly over `sample_ranges`
    (the family's declared ranges) or the box the training tasks span (`uniform_task_sampler`)."""
    train = make_family(params_fn(train_raw), train_raw, train_raw, np.arange(len(train_raw)), names)
    held_ids = nearest_task(heldout_raw, train_raw)
    heldout = make_family(params_fn(heldout_raw), heldout_raw, train_raw, held_ids, names)
    return FamilySpec(name, env, train, heldout, sample_task=uniform_task_sampler(params_fn, train_raw, sample_ranges))

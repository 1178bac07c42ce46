"""Your own MJCF file as a family of N tasks (`family=mjcf family.xml=robot.xml`).

The tasks differ in named model quantities (`vary`, names as in `overrides`: e.g.
`body:upper_arm.mass`, `joint:elbow.damping`, `actuator:shoulder.gear`), written into the
`mjx.Model` inside the traced step. The reward is a sum of declarative terms (`REWARDS`), the
observation a list of named pieces (`OBSERVATIONS`); every name is checked against the model,
a bad one is one line listing the names the model has.

The state carried is the whole `mjx.Data` (contacts' warm start, actuator activations and
sensors included), so any model steps as MuJoCo steps it. An action `[nu]` is squashed into each
limited actuator's control range (`ctrl = low + (tanh(a) + 1) / 2 (high - low)`; so leave
the policy unsquashed, `trainer.tanh=false`); an unlimited actuator gets `a`. Episodes start
at the model's `qpos0` and zero velocity (or a keyframe's qpos and qvel) with uniform noise of
`init_noise` on the hinge and slide coordinates and on qvel, run `horizon` steps of `frame_skip` physics steps each, and end
early only on a non-finite state (absorbing: reward 0 from then on).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gensp_jax.errors import ConfigError, Range, check_range
from gensp_jax.tasks.base import Env
from gensp_jax.tasks.linear import FamilySpec
from gensp_jax.tasks.mjx import overrides as ov
from gensp_jax.tasks.mjx.base import as_float32, device_arrays, host_arrays, mjx_module, physics_spec

# term -> its keys: (required, optional with defaults). Each term is weighted (`weight`, default 1).
REWARDS = {
    "reach": (("site", "target"), {"weight": 1.0}),      # -w |site - target| (target: [x, y, z] or a site)
    "track": (("joint", "target"), {"weight": 1.0}),     # -w (q_joint - target)^2 (hinge or slide joint)
    "upright": (("body",), {"axis": (0.0, 0.0, 1.0), "weight": 1.0}),  # w (body's axis in world) . z
    "control": ((), {"weight": 0.01}),                   # -w |ctrl|^2
}
OBSERVATIONS = ("qpos", "qvel", "site:NAME (world position)", "sensor:NAME (its readings)")


@struct.dataclass
class MJCFState:
    """One episode's state: the whole `mjx.Data` and alive `[]` (False once non-finite)."""

    data: object
    alive: jax.Array


@dataclasses.dataclass(frozen=True)
class RewardTerm:
    """One resolved reward term: `kind`, the ids it reads, its target and weight."""

    kind: str
    weight: float
    element: int = -1                  # site / joint qpos address / body
    target: tuple[float, ...] = ()     # a fixed target point or joint value
    target_site: int = -1              # reach: a site of the model as the target (-1: `target`)
    axis: tuple[float, ...] = ()


@dataclasses.dataclass(frozen=True)
class ObsPiece:
    """One resolved observation piece: `kind` (qpos, qvel, site, sensor) and its slice."""

    kind: str
    start: int = 0
    size: int = 0


@dataclasses.dataclass(frozen=True, eq=False)
class MJCFEnv(Env):
    """A user's MJCF model with per-task overrides, declarative rewards and observations.
    Hashed by identity (jit's static arguments): one env per family."""

    path: str
    overrides: tuple[ov.FieldOverride, ...]
    rewards: tuple[RewardTerm, ...]
    pieces: tuple[ObsPiece, ...]
    obs_dim: int
    act_dim: int
    horizon: int
    discount: float
    frame_skip: int = 1
    init_noise: float = 0.01
    keyframe: int = -1

    @functools.cached_property
    def mj_model(self):
        return load_model(self.path)

    @functools.cached_property
    def model(self):
        with jax.ensure_compile_time_eval():
            return host_arrays(mjx_module().put_model(self.mj_model))

    @functools.cached_property
    def template(self):
        with jax.ensure_compile_time_eval():
            return host_arrays(mjx_module().make_data(self.mj_model))

    def model_for(self, task):
        return ov.apply(device_arrays(self.model), self.overrides, task, self.mj_model.body_parentid)

    def ctrl(self, action):
        m = self.mj_model
        limited = np.asarray(m.actuator_ctrllimited, bool)
        lo, hi = (np.asarray(m.actuator_ctrlrange[:, k], np.float32) for k in (0, 1))
        squashed = lo + 0.5 * (jnp.tanh(action) + 1.0) * (hi - lo)
        return jnp.where(limited, squashed, action)

    def reset(self, key, task) -> MJCFState:
        m = self.mj_model
        qpos0 = m.key_qpos[self.keyframe] if self.keyframe >= 0 else m.qpos0
        qvel0 = m.key_qvel[self.keyframe] if self.keyframe >= 0 else np.zeros(m.nv)
        key_q, key_v = jax.random.split(key)
        noise = lambda k, n: jax.random.uniform(k, (n,), minval=-1, maxval=1) * self.init_noise
        # noise on the hinge and slide coordinates only (a free or ball joint's quaternion stays one)
        scalar = np.zeros(m.nq, np.float32)
        for j in range(m.njnt):
            if int(m.jnt_type[j]) in (2, 3):
                scalar[m.jnt_qposadr[j]] = 1.0
        qpos = jnp.asarray(qpos0, jnp.float32) + scalar * noise(key_q, m.nq)
        qvel = jnp.asarray(qvel0, jnp.float32) + noise(key_v, m.nv)
        data = device_arrays(self.template).replace(qpos=qpos, qvel=qvel)
        return MJCFState(data=mjx_module().forward(self.model_for(task), data), alive=jnp.ones((), bool))

    def step(self, key, task, state: MJCFState, action):
        del key  # deterministic physics
        mjx = mjx_module()
        model = self.model_for(task)
        ctrl = self.ctrl(action)
        data = state.data.replace(ctrl=ctrl)
        data = jax.lax.fori_loop(0, self.frame_skip, lambda _, d: mjx.step(model, d), data)
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        alive = state.alive & finite
        data = jax.tree.map(lambda new, old: jnp.where(alive, new, old), data, state.data)
        reward = jnp.where(alive, self.reward(data, ctrl), 0.0)
        return MJCFState(data=data, alive=alive), reward, ~alive

    def reward(self, data, ctrl) -> jax.Array:
        total = jnp.zeros(())
        for r in self.rewards:
            if r.kind == "reach":
                target = data.site_xpos[r.target_site] if r.target_site >= 0 else jnp.asarray(r.target)
                d = data.site_xpos[r.element] - target
                total = total - r.weight * jnp.sqrt(jnp.sum(d**2) + 1e-4)
            elif r.kind == "track":
                total = total - r.weight * (data.qpos[r.element] - r.target[0]) ** 2
            elif r.kind == "upright":
                total = total + r.weight * (data.xmat[r.element] @ jnp.asarray(r.axis))[2]
            else:  # control
                total = total - r.weight * jnp.sum(ctrl**2)
        return total

    def observe(self, task, state: MJCFState):
        d = state.data
        parts = {"qpos": lambda p: d.qpos, "qvel": lambda p: d.qvel, "site": lambda p: d.site_xpos[p.start],
                 "sensor": lambda p: d.sensordata[p.start:p.start + p.size]}
        return jnp.concatenate([jnp.reshape(parts[p.kind](p), (-1,)) for p in self.pieces])


@functools.lru_cache(maxsize=8)
def load_model(path: str):
    """The compiled `mujoco.MjModel` of an MJCF file; a missing or bad file is one line."""
    import mujoco

    if not os.path.isfile(path):
        raise ConfigError("family.xml", f"{path}: no such file")
    try:
        return mujoco.MjModel.from_xml_path(path)
    except ValueError as e:
        raise ConfigError("family.xml", f"{path}: {str(e).splitlines()[0] if str(e) else 'not a valid MJCF file'}") \
            from None


def _term(name: str, values, mj_model) -> RewardTerm:
    """One reward term from its config, names resolved on the model."""
    if name not in REWARDS:
        raise ConfigError(f"family.reward.{name}", f"unknown reward term; allowed: {', '.join(REWARDS)}")
    required, optional = REWARDS[name]
    values = dict(values or {})
    for key in values:
        if key not in required and key not in optional:
            raise ConfigError(f"family.reward.{name}.{key}", f"unknown key; allowed: {', '.join((*required, *optional))}")
    for key in required:
        if key not in values:
            raise ConfigError(f"family.reward.{name}", f"needs {', '.join(required)}")
    field = lambda key: f"family.reward.{name}.{key}"
    args = {k: values.get(k, v) for k, v in optional.items()}
    weight = float(check_range(field("weight"), args["weight"]))
    if name == "reach":
        site = ov.element_id(mj_model, "site", values["site"], field("site"))
        target = values["target"]
        if isinstance(target, str):
            return RewardTerm(name, weight, site, target_site=ov.element_id(mj_model, "site", target, field("target")))
        return RewardTerm(name, weight, site, target=_vector(field("target"), target, 3))
    if name == "track":
        j = ov.element_id(mj_model, "joint", values["joint"], field("joint"))
        if int(mj_model.jnt_type[j]) not in (2, 3):
            raise ConfigError(field("joint"), f"{values['joint']!r} is not a hinge or slide joint")
        return RewardTerm(name, weight, int(mj_model.jnt_qposadr[j]), target=(float(check_range(field("target"),
                                                                                                  values["target"])),))
    if name == "upright":
        b = ov.element_id(mj_model, "body", values["body"], field("body"))
        return RewardTerm(name, weight, b, axis=_vector(field("axis"), args["axis"], 3))
    return RewardTerm(name, weight)


def _vector(field: str, value, n: int) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ConfigError(field, f"must be a list of {n} numbers, got {value!r}")
    return tuple(float(check_range(field, v)) for v in value)


def _piece(entry: str, mj_model) -> ObsPiece:
    """One observation piece from its name."""
    if entry in ("qpos", "qvel"):
        return ObsPiece(entry, 0, mj_model.nq if entry == "qpos" else mj_model.nv)
    kind, sep, name = str(entry).partition(":")
    if not sep or kind not in ("site", "sensor"):
        raise ConfigError("family.observe", f"unknown entry {entry!r}; allowed: {', '.join(OBSERVATIONS)}")
    i = ov.element_id(mj_model, kind, name, "family.observe")
    if kind == "site":
        return ObsPiece("site", i, 3)
    return ObsPiece("sensor", int(mj_model.sensor_adr[i]), int(mj_model.sensor_dim[i]))


def mjcf(
    xml: str | None = None, n_tasks: int = 8, vary=None, reward=None, observe: tuple = ("qpos", "qvel"),
    horizon: int = 100, gamma: float = 0.99, frame_skip: int = 1, init_noise: float = 0.01, keyframe=None,
    seed: int = 0, tasks=None, heldout_tasks=None, n_heldout: int = 8, xml_sha256: str | None = None,
) -> FamilySpec:
    """N tasks of the MJCF model at `xml` (relative paths: from the working directory) differing
    in the quantities of `vary` (name -> `[low, high]`; none: N copies), drawn uniformly
    (seeded) or given as rows `tasks` / `heldout_tasks` (values in sorted-name order). reward:
    term -> its keys (`REWARDS`); observe: a list of `OBSERVATIONS`. Descriptor: the values.
    xml_sha256: the file's digest when the config was written (gensp-train records it); a file
    that has changed since is refused."""
    if not isinstance(xml, str) or not xml:
        raise ConfigError("family.xml", "give the path of your MJCF file (family.xml=path/to/robot.xml)")
    path = os.path.abspath(os.path.expanduser(xml))
    if xml_sha256 is not None and os.path.isfile(path):
        with open(path, "rb") as f:
            if hashlib.sha256(f.read()).hexdigest() != xml_sha256:
                raise ConfigError("family.xml", f"{path} has changed since this config was written (its sha256 is "
                                 "not family.xml_sha256): the run's model is gone")
    mj_model = load_model(path)
    if mj_model.nu == 0:
        raise ConfigError("family.xml", f"{path}: the model has no actuators: nothing to control")
    if not isinstance(reward, Mapping) or not reward:
        raise ConfigError("family.reward", f"give at least one term (term: {{keys}}); allowed: {', '.join(REWARDS)}")
    if not isinstance(observe, (list, tuple)) or not observe:
        raise ConfigError("family.observe", f"must be a list of entries; allowed: {', '.join(OBSERVATIONS)}")
    key_id = -1
    if keyframe is not None:
        if not isinstance(keyframe, str):
            raise ConfigError("family.keyframe", f"must be the name of a keyframe of the model or null, got {keyframe!r}")
        key_id = ov.element_id(mj_model, "key", keyframe, "family.keyframe")
    check_range("family.init_noise", init_noise, Range(ge=0))
    vary = dict(vary or {})
    resolved = ov.resolve(mj_model, vary)
    train, held, ranges = ov.task_values(resolved, vary, n_tasks, seed, tasks, heldout_tasks, n_heldout)
    rewards = tuple(_term(name, values, mj_model) for name, values in sorted(reward.items()))
    pieces = tuple(_piece(e, mj_model) for e in observe)
    env = MJCFEnv(path=path, overrides=resolved, rewards=rewards, pieces=pieces,
                  obs_dim=sum(p.size for p in pieces), act_dim=int(mj_model.nu), horizon=int(horizon),
                  discount=float(gamma), frame_skip=int(frame_skip), init_noise=float(init_noise), keyframe=key_id)
    return physics_spec(f"mjcf:{os.path.basename(path)}", env, as_float32, [o.name for o in resolved], train, held,
                        sample_ranges=ranges)

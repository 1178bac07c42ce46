"""Planar k-link reacher on MJX (k = 2 or 3): link lengths and masses vary, and the target is
part of the task (goal-conditioned). `reacher_multi`: 2- and 3-link arms in one family
(several embodiments in common padded spaces, `tasks.embodiment`).

qpos = joint angles q `[k]`, qvel `[k]`; observation [cos q, sin q, q_dot, tip - target]
(`3 k + 2`); one torque motor per joint (gear 1 N m). The fingertip is computed in closed form,
tip = sum_j l_j (cos phi_j, sin phi_j), phi_j = q_0 + ... + q_j (the tests check it against
MJX's own kinematics of the overridden model). Reward terms: distance -|tip - target| (smoothed
at 0 by 1e-2), effort -0.01 |ctrl|^2.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax.tasks.base import make_family, nearest_task
from gensp_jax.tasks.embodiment import EmbodimentEnv, PaddedEnv
from gensp_jax.tasks.linear import FamilySpec
from gensp_jax.tasks.mjx.base import (
    MJXEnv, PhysState, as_float32, body_id, check_range, explicit_tasks, physics_spec, sample_tasks, uniform,
)


@struct.dataclass
class ReacherParams:
    """One task (or `[N]`): lengths `[k]` m, masses `[k]` kg, target `[2]` m. In a family of
    several arms the lengths and masses are padded with zeros to the longest arm; a k-link env
    reads its first k."""

    lengths: jax.Array
    masses: jax.Array
    target: jax.Array


def fingertip(q: jax.Array, lengths: jax.Array) -> jax.Array:
    """`[2]` planar fingertip of joint angles `q [k]` and link lengths `[k]`."""
    phi = jnp.cumsum(q)
    return jnp.stack([jnp.sum(lengths * jnp.cos(phi)), jnp.sum(lengths * jnp.sin(phi))])


def rod_x_inertia(mass, length, radius: float = 0.02) -> jax.Array:
    """`[3]` principal inertia of a thin uniform rod along its local x axis (about its centre)."""
    transverse = mass * length**2 / 12.0
    return jnp.stack([0.5 * mass * radius**2, transverse, transverse])


@dataclasses.dataclass(frozen=True, eq=False)
class ReacherEnv(MJXEnv):
    n_links: int = 2
    xml: str = "reacher2.xml"
    obs_dim: int = 8
    act_dim: int = 2
    horizon: int = 50
    discount: float = 0.99
    frame_skip: int = 4

    def overrides(self, task: ReacherParams):
        m = self.model
        links = [body_id(self.mj_model, f"link{j}") for j in range(self.n_links)]
        mass, ipos, inertia, pos, site_pos = (jnp.asarray(x) for x in (
            m.body_mass, m.body_ipos, m.body_inertia, m.body_pos, m.site_pos))
        for j, b in enumerate(links):
            l_j, m_j = task.lengths[j], task.masses[j]
            mass = mass.at[b].set(m_j)
            ipos = ipos.at[b].set(jnp.stack([0.5 * l_j, 0.0, 0.0]))
            inertia = inertia.at[b].set(rod_x_inertia(m_j, l_j))
            if j + 1 < self.n_links:  # the next link hangs at this one's end
                pos = pos.at[links[j + 1]].set(jnp.stack([l_j, 0.0, 0.0]))
            else:
                site_pos = site_pos.at[0].set(jnp.stack([l_j, 0.0, 0.0]))
        return {"body_mass": mass, "body_ipos": ipos, "body_inertia": inertia, "body_pos": pos,
                "site_pos": site_pos}

    def init_qpos_qvel(self, key, task):
        key_q, key_v = jax.random.split(key)
        k = self.n_links
        return uniform(key_q, -0.1, 0.1, (k,)), uniform(key_v, -0.05, 0.05, (k,))

    def reward(self, task: ReacherParams, state: PhysState, ctrl):
        d = fingertip(state.qpos, task.lengths[: self.n_links]) - task.target
        terms = {"distance": -jnp.sqrt(jnp.sum(d**2) + 1e-4), "effort": -0.01 * jnp.sum(ctrl**2)}
        return sum(terms.values()), terms

    def observe(self, task: ReacherParams, state: PhysState):
        d = fingertip(state.qpos, task.lengths[: self.n_links]) - task.target
        return jnp.concatenate([jnp.cos(state.qpos), jnp.sin(state.qpos), state.qvel, d])

    # The target is task data outside the model: a renderer draws it as a marker.
    target_in_task = True

    def markers(self, task: ReacherParams) -> jax.Array:
        """`[1, 3]` world points a renderer draws for the task: its target."""
        return jnp.concatenate([task.target, jnp.zeros(1)])[None]


def reacher_env(n_links: int, horizon: int, gamma: float, frame_skip: int) -> ReacherEnv:
    if n_links not in (2, 3):
        raise ConfigError("family.n_links", f"{n_links!r}; allowed: 2, 3")
    return ReacherEnv(n_links=n_links, xml=f"reacher{n_links}.xml", obs_dim=3 * n_links + 2,
                      act_dim=n_links, horizon=int(horizon), discount=float(gamma), frame_skip=int(frame_skip))


def reacher_raw(k: int, lengths, masses, target_radius, n: int, seed: int) -> np.ndarray:
    """`[n, 2 k + 2]` rows [lengths (k), masses (k), target_x, target_y]: lengths and masses
    uniform in their ranges, the target at a uniform angle and a radius uniform in
    `target_radius` (fractions of the arm's reach)."""
    phys = sample_tasks([lengths] * k + [masses] * k, n, seed)
    rng = np.random.default_rng(seed + 1000)
    reach = phys[:, :k].sum(1)
    radius = reach * rng.uniform(target_radius[0], target_radius[1], size=n)
    angle = rng.uniform(-np.pi, np.pi, size=n)
    return np.concatenate([phys, np.stack([radius * np.cos(angle), radius * np.sin(angle)], 1)], 1)


def reacher_params(k: int):
    def params(raw: np.ndarray) -> ReacherParams:
        raw = as_float32(raw)
        return ReacherParams(lengths=raw[:, :k], masses=raw[:, k:2 * k], target=raw[:, 2 * k:])
    return params


def reacher_names(k: int) -> tuple[str, ...]:
    return tuple(f"length{j}" for j in range(k)) + tuple(f"mass{j}" for j in range(k)) + ("target_x", "target_y")


def check_reacher_ranges(lengths, masses, target_radius):
    ranges = check_range("lengths", lengths), check_range("masses", masses), check_range("target_radius", target_radius)
    if ranges[2][1] > 1.0:
        raise ConfigError("family.target_radius", f"fractions of the reach must be <= 1, got {list(target_radius)!r}")
    return ranges


def reacher(
    n_tasks: int = 8, n_links: int = 2, lengths: tuple = (0.6, 1.0), masses: tuple = (0.5, 1.5),
    target_radius: tuple = (0.3, 0.85), horizon: int = 50, gamma: float = 0.99, frame_skip: int = 4,
    seed: int = 0, tasks=None, heldout_tasks=None, n_heldout: int = 8,
) -> FamilySpec:
    """N k-link reachers: lengths and masses per link uniform in the ranges, a target per task
    (see `reacher_raw`); `tasks` / `heldout_tasks` rows [lengths, masses, target_x, target_y]
    override the draws. Descriptor: those 2 k + 2 numbers."""
    env = reacher_env(n_links, horizon, gamma, frame_skip)
    lengths, masses, target_radius = check_reacher_ranges(lengths, masses, target_radius)
    k, cols = n_links, 2 * n_links + 2
    train = (reacher_raw(k, lengths, masses, target_radius, n_tasks, seed) if tasks is None
             else explicit_tasks("tasks", tasks, cols))
    held = (reacher_raw(k, lengths, masses, target_radius, n_heldout, seed + 1) if heldout_tasks is None
            else explicit_tasks("heldout_tasks", heldout_tasks, cols))
    return physics_spec("reacher", env, reacher_params(k), reacher_names(k), train, held)


def reacher_obs_index(k: int, k_max: int) -> tuple[int, ...]:
    """Slots of a k-link observation [cos q, sin q, q_dot, tip - target] in the common k_max-link
    one: joint j's cosine, sine and velocity sit in the same slots for every arm."""
    joints = lambda block: [block * k_max + j for j in range(k)]
    return tuple(joints(0) + joints(1) + joints(2) + [3 * k_max, 3 * k_max + 1])


def reacher_multi_names(k_max: int) -> tuple[str, ...]:
    return ("n_links",) + reacher_names(k_max)


def reacher_multi_raw(links, k_max, lengths, masses, target_radius, n_per: int, seed: int) -> np.ndarray:
    """`[G n_per, 2 k_max + 3]` rows [n_links, lengths, masses (zero-padded to k_max), target]
    of n_per tasks per arm, ordered by arm (each arm's draws as `reacher_raw`)."""
    rows = []
    for k in links:
        raw = reacher_raw(k, lengths, masses, target_radius, n_per, seed + 97 * k)
        pad = np.zeros((n_per, k_max - k))
        rows.append(np.concatenate([np.full((n_per, 1), k), raw[:, :k], pad, raw[:, k:2 * k], pad, raw[:, 2 * k:]], 1))
    return np.concatenate(rows)


def reacher_multi(
    n_tasks: int = 8, links: tuple = (2, 3), lengths: tuple = (0.6, 1.0), masses: tuple = (0.5, 1.5),
    target_radius: tuple = (0.3, 0.85), horizon: int = 50, gamma: float = 0.99, frame_skip: int = 4,
    seed: int = 0, n_heldout: int = 8,
) -> FamilySpec:
    """Reachers of several arms (`links`, e.g. 2 and 3 links): N / len(links) tasks per arm,
    lengths, masses and targets drawn per task as in `reacher`. Every arm lives in the common
    spaces of the longest one (k_max = max(links)): observation `[3 k_max + 2]` (joint j's
    features in the same slots for every arm, zeros for missing joints), action `[k_max]` (an arm
    reads its first k). Descriptor: [n_links, lengths, masses (zero-padded), target]: the
    embodiment is part of the context. Held-out tasks: n_heldout / len(links) per arm, each
    with the nearest training task of the same arm."""
    links = tuple(int(k) for k in links)
    if len(links) < 2 or len(set(links)) != len(links) or any(k not in (2, 3) for k in links):
        raise ConfigError("family.links", f"need at least two distinct arms from 2, 3; got {list(links)!r}")
    for field, n in (("n_tasks", n_tasks), ("n_heldout", n_heldout)):
        if n % len(links):
            raise ConfigError(f"family.{field}", f"{n} does not split evenly over the {len(links)} arms {list(links)}")
    lengths, masses, target_radius = check_reacher_ranges(lengths, masses, target_radius)
    k_max = max(links)
    members = tuple(PaddedEnv(reacher_env(k, horizon, gamma, frame_skip), obs_dim=3 * k_max + 2, act_dim=k_max,
                              obs_index=reacher_obs_index(k, k_max), name=f"reacher{k}") for k in links)
    env = EmbodimentEnv(members)
    names = reacher_multi_names(k_max)

    def params(raw):
        raw = as_float32(raw)
        return ReacherParams(lengths=raw[:, 1:1 + k_max], masses=raw[:, 1 + k_max:1 + 2 * k_max],
                             target=raw[:, 1 + 2 * k_max:])

    def family(raw, reference, ids, n_per):
        groups = (n_per,) * len(links)
        arm = np.repeat(np.arange(len(links)), n_per)
        return make_family(params(raw), raw, reference, ids, names).replace(
            groups=groups, obs_mask=np.stack([members[g].obs_mask for g in arm]),
            act_mask=np.stack([members[g].act_mask for g in arm]))

    n_train, n_held = n_tasks // len(links), n_heldout // len(links)
    train_raw = reacher_multi_raw(links, k_max, lengths, masses, target_radius, n_train, seed)
    held_raw = reacher_multi_raw(links, k_max, lengths, masses, target_radius, n_held, seed + 1)
    held_ids = np.concatenate([g * n_train + nearest_task(held_raw[g * n_held:(g + 1) * n_held],
                                                          train_raw[g * n_train:(g + 1) * n_train])
                               for g in range(len(links))])
    return FamilySpec("reacher_multi", env, family(train_raw, train_raw, np.arange(n_tasks), n_train),
                      family(held_raw, train_raw, held_ids, n_held))

"""Planar k-link reacher on MJX (k = 2 or 3): link lengths and masses vary, and the target is
part of the task (goal-conditioned).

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

from gensp_jax.tasks.linear import FamilySpec
from gensp_jax.tasks.mjx.base import (
    MJXEnv, PhysState, body_id, check_range, explicit_tasks, physics_spec, sample_tasks, uniform,
)


@struct.dataclass
class ReacherParams:
    """One task (or `[N]`): lengths `[k]` m, masses `[k]` kg, target `[2]` m."""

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
        d = fingertip(state.qpos, task.lengths) - task.target
        terms = {"distance": -jnp.sqrt(jnp.sum(d**2) + 1e-4), "effort": -0.01 * jnp.sum(ctrl**2)}
        return sum(terms.values()), terms

    def observe(self, task: ReacherParams, state: PhysState):
        d = fingertip(state.qpos, task.lengths) - task.target
        return jnp.concatenate([jnp.cos(state.qpos), jnp.sin(state.qpos), state.qvel, d])


def reacher_env(n_links: int, horizon: int, gamma: float, frame_skip: int) -> ReacherEnv:
    if n_links not in (2, 3):
        raise ValueError(f"family.n_links: {n_links!r}; allowed: 2, 3")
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
        raw = np.asarray(raw, np.float32)
        return ReacherParams(lengths=raw[:, :k], masses=raw[:, k:2 * k], target=raw[:, 2 * k:])
    return params


def reacher_names(k: int) -> tuple[str, ...]:
    return tuple(f"length{j}" for j in range(k)) + tuple(f"mass{j}" for j in range(k)) + ("target_x", "target_y")


def check_reacher_ranges(lengths, masses, target_radius):
    ranges = check_range("lengths", lengths), check_range("masses", masses), check_range("target_radius", target_radius)
    if ranges[2][1] > 1.0:
        raise ValueError(f"family.target_radius: fractions of the reach must be <= 1, got {list(target_radius)!r}")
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

"""Pendulum swing-up / balance on MJX: a uniform rod whose mass, length and hinge damping vary.

State qpos = [theta] (0 upright), qvel = [theta_dot]; observation [cos theta, sin theta,
theta_dot]; one torque actuator (gear 2 N m, so heavy long rods must be pumped up). Reward
terms (gym's Pendulum cost, made smooth): upright 2 (1 - cos theta) ~ theta^2, velocity
0.1 theta_dot^2, effort 0.001 torque^2, all subtracted. `start: down` is the swing-up task
(from hanging, theta ~ pi +- 0.1), `start: up` the balance task (theta ~ 0 +- 0.1).

Small-angle physics: about the bottom, the period is 2 pi sqrt(2 L / (3 g)) (a physical
pendulum, I_pivot = m L^2 / 3, centre of mass at L / 2); the tests check it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax.tasks.linear import FamilySpec
from gensp_jax.tasks.mjx.base import (
    MJXEnv, PhysState, as_float32, body_id, check_range, explicit_tasks, physics_spec, rod_inertia, sample_tasks,
    uniform,
)

STARTS = ("down", "up")


@struct.dataclass
class PendulumParams:
    """One task (or `[N]`): mass [] kg, length [] m, damping [] N m s / rad."""

    mass: jax.Array
    length: jax.Array
    damping: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class PendulumEnv(MJXEnv):
    xml: str = "pendulum.xml"
    obs_dim: int = 3
    act_dim: int = 1
    horizon: int = 100
    discount: float = 0.99
    frame_skip: int = 4
    start: str = "down"

    def overrides(self, task: PendulumParams):
        m, pole = self.model, body_id(self.mj_model, "pole")
        return {
            "body_mass": jnp.asarray(m.body_mass).at[pole].set(task.mass),
            "body_ipos": jnp.asarray(m.body_ipos).at[pole].set(jnp.stack([0.0, 0.0, 0.5 * task.length])),
            "body_inertia": jnp.asarray(m.body_inertia).at[pole].set(rod_inertia(task.mass, task.length)),
            "dof_damping": jnp.asarray(m.dof_damping).at[0].set(task.damping),
        }

    def init_qpos_qvel(self, key, task):
        key_q, key_v = jax.random.split(key)
        centre = jnp.pi if self.start == "down" else 0.0
        return (centre + uniform(key_q, -0.1, 0.1, (1,)), uniform(key_v, -0.1, 0.1, (1,)))

    def reward(self, task, state: PhysState, ctrl):
        gear = self.mj_model.actuator_gear[0, 0]
        terms = {"upright": -2.0 * (1.0 - jnp.cos(state.qpos[0])),
                 "velocity": -0.1 * state.qvel[0] ** 2,
                 "effort": -0.001 * jnp.sum((gear * ctrl) ** 2)}
        return sum(terms.values()), terms

    def observe(self, task, state: PhysState):
        return jnp.concatenate([jnp.cos(state.qpos), jnp.sin(state.qpos), state.qvel])


def pendulum_params(raw: np.ndarray) -> PendulumParams:
    raw = as_float32(raw)
    return PendulumParams(mass=raw[:, 0], length=raw[:, 1], damping=raw[:, 2])


def pendulum(
    n_tasks: int = 8, mass: tuple = (0.5, 1.5), length: tuple = (0.5, 1.5), damping: tuple = (0.0, 0.2),
    start: str = "down", horizon: int = 100, gamma: float = 0.99, frame_skip: int = 4, seed: int = 0,
    tasks=None, heldout_tasks=None, n_heldout: int = 8,
) -> FamilySpec:
    """N pendulums with (mass, length, damping) drawn uniformly from the ranges (`seed`);
    `tasks` (rows [mass, length, damping]) overrides the draw, `heldout_tasks` the held-out
    draw (`n_heldout` tasks from the same ranges, seed + 1). Descriptor: [mass, length, damping]."""
    if start not in STARTS:
        raise ConfigError("family.start", f"unknown {start!r}; allowed: {', '.join(STARTS)}")
    ranges = [check_range("mass", mass), check_range("length", length), check_range("damping", damping, positive=False)]
    train = sample_tasks(ranges, n_tasks, seed) if tasks is None else explicit_tasks("tasks", tasks, 3)
    held = (sample_tasks(ranges, n_heldout, seed + 1) if heldout_tasks is None
            else explicit_tasks("heldout_tasks", heldout_tasks, 3))
    env = PendulumEnv(horizon=int(horizon), discount=float(gamma), frame_skip=int(frame_skip), start=start)
    return physics_spec("pendulum", env, pendulum_params, ("mass", "length", "damping"), train, held,
                        sample_ranges=ranges)

"""Cart-pole on MJX: pole length and mass and cart mass vary per task.

qpos = [x, theta] (theta = 0 upright), qvel = [x_dot, theta_dot]; observation [x, cos theta,
sin theta, x_dot, theta_dot]; one force actuator on the cart (gear 10 N). Reward terms, all
smooth: upright cos theta, centre -0.1 x^2, velocity -0.01 theta_dot^2, effort -0.01 ctrl^2.
`start: up` is the balance task (theta, x ~ +-0.2, +-0.1), `start: down` the swing-up.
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

STARTS = ("up", "down")


@struct.dataclass
class CartPoleParams:
    """One task (or `[N]`): pole_length [] m, pole_mass [] kg, cart_mass [] kg."""

    pole_length: jax.Array
    pole_mass: jax.Array
    cart_mass: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class CartPoleEnv(MJXEnv):
    xml: str = "cartpole.xml"
    obs_dim: int = 5
    act_dim: int = 1
    horizon: int = 100
    discount: float = 0.99
    frame_skip: int = 4
    start: str = "up"

    def overrides(self, task: CartPoleParams):
        m = self.model
        cart, pole = body_id(self.mj_model, "cart"), body_id(self.mj_model, "pole")
        return {
            "body_mass": jnp.asarray(m.body_mass).at[cart].set(task.cart_mass).at[pole].set(task.pole_mass),
            "body_ipos": jnp.asarray(m.body_ipos).at[pole].set(jnp.stack([0.0, 0.0, 0.5 * task.pole_length])),
            "body_inertia": jnp.asarray(m.body_inertia).at[pole].set(rod_inertia(task.pole_mass, task.pole_length)),
        }

    def init_qpos_qvel(self, key, task):
        key_x, key_t, key_v = jax.random.split(key, 3)
        centre = 0.0 if self.start == "up" else jnp.pi
        qpos = jnp.concatenate([uniform(key_x, -0.1, 0.1, (1,)), centre + uniform(key_t, -0.2, 0.2, (1,))])
        return qpos, uniform(key_v, -0.1, 0.1, (2,))

    def reward(self, task, state: PhysState, ctrl):
        terms = {"upright": jnp.cos(state.qpos[1]), "centre": -0.1 * state.qpos[0] ** 2,
                 "velocity": -0.01 * state.qvel[1] ** 2, "effort": -0.01 * jnp.sum(ctrl**2)}
        return sum(terms.values()), terms

    def observe(self, task, state: PhysState):
        x, theta = state.qpos[0], state.qpos[1]
        return jnp.stack([x, jnp.cos(theta), jnp.sin(theta), state.qvel[0], state.qvel[1]])


def cartpole_params(raw: np.ndarray) -> CartPoleParams:
    raw = as_float32(raw)
    return CartPoleParams(pole_length=raw[:, 0], pole_mass=raw[:, 1], cart_mass=raw[:, 2])


def cartpole(
    n_tasks: int = 8, pole_length: tuple = (0.5, 1.5), pole_mass: tuple = (0.05, 0.5),
    cart_mass: tuple = (0.5, 2.0), start: str = "up", horizon: int = 100, gamma: float = 0.99,
    frame_skip: int = 4, seed: int = 0, tasks=None, heldout_tasks=None, n_heldout: int = 8,
) -> FamilySpec:
    """N cart-poles with (pole_length, pole_mass, cart_mass) drawn uniformly from the ranges;
    `tasks` / `heldout_tasks` (rows of those three) override the draws. Descriptor: the three."""
    if start not in STARTS:
        raise ConfigError("family.start", f"unknown {start!r}; allowed: {', '.join(STARTS)}")
    ranges = [check_range("pole_length", pole_length), check_range("pole_mass", pole_mass),
              check_range("cart_mass", cart_mass)]
    train = sample_tasks(ranges, n_tasks, seed) if tasks is None else explicit_tasks("tasks", tasks, 3)
    held = (sample_tasks(ranges, n_heldout, seed + 1) if heldout_tasks is None
            else explicit_tasks("heldout_tasks", heldout_tasks, 3))
    env = CartPoleEnv(horizon=int(horizon), discount=float(gamma), frame_skip=int(frame_skip), start=start)
    return physics_spec("cartpole", env, cartpole_params, ("pole_length", "pole_mass", "cart_mass"), train, held,
                        sample_ranges=ranges)

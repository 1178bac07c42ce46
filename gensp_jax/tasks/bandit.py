"""K-armed bandit tasks (problem 3, negative transfer): one-step episodes, a reward table per task.

The observation is constant, so a generalist without a task descriptor must play the same arm
distribution on every task: with the problem's two tasks (r_1 = [1, 0], r_2 = [0, 1]) its mean
return is 1/2 whatever it learns, while specialists (or a generalist told the task) get 1.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax.tasks.base import Env, make_family
from gensp_jax.tasks.linear import FamilySpec


@struct.dataclass
class BanditParams:
    """rewards `[K]` mean reward of each arm; noise_std `[]` Gaussian reward noise."""

    rewards: jax.Array
    noise_std: jax.Array


@dataclasses.dataclass(frozen=True)
class BanditEnv(Env):
    """One pull per episode; actions are arm indices (int32 `[]`, `n_actions` arms), the
    observation is `[0.]`; the optimum is closed-form (`optimal_action`, `optimal_return`)."""

    n_actions: int = dataclasses.field()  # required: `field()`, or it would default to `Env`'s None
    obs_dim: int = 1
    act_dim: int = 1
    horizon: int = 1
    discount: float = 1.0

    def reset(self, key, task: BanditParams):
        return jnp.zeros((self.obs_dim,), jnp.float32)

    def step(self, key, task: BanditParams, state, action):
        reward = task.rewards[action] + task.noise_std * jax.random.normal(key)
        return state, reward, jnp.ones((), bool)

    def observe(self, task: BanditParams, state):
        return state

    def optimal_action(self, task: BanditParams):
        """The best arm (the expert that records demonstrations)."""
        return jnp.argmax(task.rewards).astype(jnp.int32)

    def optimal_return(self, task: BanditParams):
        """Exact J_i(pi_i*): the best arm's mean reward."""
        return jnp.max(task.rewards)


def default_tables(n_tasks: int, n_arms: int) -> np.ndarray:
    """Task i pays 1 for arm i mod K and 0 otherwise (problem 3's tables for N = K = 2)."""
    table = np.zeros((n_tasks, n_arms), np.float32)
    table[np.arange(n_tasks), np.arange(n_tasks) % n_arms] = 1.0
    return table


def bandit(n_tasks: int = 2, n_arms: int = 2, reward_tables=None, noise_std: float = 0.0) -> FamilySpec:
    """Bandit family; `reward_tables` (N lists of K numbers) overrides `default_tables`.
    The descriptor is the task's reward table; the held-out split is the training tasks."""
    table = default_tables(n_tasks, n_arms) if reward_tables is None else np.asarray(reward_tables, np.float32)
    if table.shape != (n_tasks, n_arms):
        raise ConfigError("family.reward_tables", f"shape {table.shape}, expected ({n_tasks}, {n_arms})")
    params = BanditParams(rewards=table, noise_std=np.full((n_tasks,), noise_std, np.float32))
    names = tuple(f"r{k}" for k in range(n_arms))
    family = make_family(params, table, table, np.arange(n_tasks), names)
    return FamilySpec("bandit", BanditEnv(n_actions=n_arms), family, family)

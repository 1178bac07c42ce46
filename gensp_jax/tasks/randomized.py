"""Domain randomization as an env: each episode plays task parameters drawn at its reset.

`RandomizedEnv(env, sample)` ignores the task a lane is given and draws one from
`sample(key) -> one task's params` when the episode starts; the draw is part of the episode's
state, so every step of it sees the same physics. Trained with context `none`, the generalist
on it is the field's usual baseline: one policy robust over the task distribution, told nothing
of the task at hand (`populations.dr_generalist`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gensp_jax.tasks.base import Env, PyTree, TaskFamily


@struct.dataclass
class RandomizedState:
    """task: the params this episode drew; inner: the wrapped env's state."""

    task: PyTree
    inner: PyTree


@dataclasses.dataclass(frozen=True, eq=False)
class RandomizedEnv(Env):
    """`env` with each episode's task drawn by `sample` at reset (hashed by identity)."""

    env: Any
    sample: Callable[[jax.Array], PyTree]
    obs_dim: int
    act_dim: int
    horizon: int
    discount: float

    @property
    def n_actions(self):
        return self.env.n_actions

    def reset(self, key, task) -> RandomizedState:
        key_task, key_reset = jax.random.split(key)
        drawn = self.sample(key_task)
        return RandomizedState(task=drawn, inner=self.env.reset(key_reset, drawn))

    def step(self, key, task, state: RandomizedState, action):
        inner, reward, done = self.env.step(key, state.task, state.inner, action)
        return state.replace(inner=inner), reward, done

    def observe(self, task, state: RandomizedState):
        return self.env.observe(state.task, state.inner)


def training_tasks_sampler(family: TaskFamily) -> Callable[[jax.Array], PyTree]:
    """`sample(key)`: one of `family`'s tasks, drawn by its weights rho (`train_distribution: tasks`)."""
    params = jax.tree.map(np.asarray, family.params)
    weights = np.asarray(family.weights, np.float32)

    def sample(key):
        i = jax.random.choice(key, weights.shape[0], p=weights)
        return jax.tree.map(lambda p: jnp.asarray(p)[i], params)

    return sample


def randomized(env: Env, sample) -> RandomizedEnv:
    return RandomizedEnv(env=env, sample=sample, obs_dim=env.obs_dim, act_dim=env.act_dim, horizon=env.horizon,
                         discount=env.discount)

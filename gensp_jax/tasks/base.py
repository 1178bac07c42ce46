"""Env protocol and TaskFamily: static dynamics code plus per-task data.

An env is a small hashable object whose methods are pure functions of ONE task's params and ONE
episode's state; callers vmap over tasks and episodes. A `TaskFamily` is data: the per-task
params with a leading `[N]` axis, the descriptor each task shows a descriptor-conditioned
policy, and the task distribution rho.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

PyTree = Any


class Env(Protocol):
    """Pure single-task, single-episode dynamics. Static facts are plain (hashable) fields.

    Capabilities are declared, never probed: an env class names `Env` as its base and overrides
    these defaults (a dataclass field doing so needs `= dataclasses.field()`, else it defaults to
    None). They are no dataclass fields: an env's repr and hash stay its own fields'.
      n_actions: how many discrete actions (an action is an int32 index `[]`); None: continuous.
      members: the env of each embodiment group (`tasks.embodiment.EmbodimentEnv`); None: one.
      optimal_return(task) -> []: the exact J_i(pi_i*) of one task (bandits); None where no closed
        form is known here (the linear families' is `oracles.lqr`'s, a policy).
      optimal_action(task): the optimal state-independent action (a bandit's best arm); or None.
    """

    obs_dim: int
    act_dim: int
    horizon: int
    discount: float
    n_actions: int | None = None
    members: tuple[Env, ...] | None = None
    optimal_return: Callable[[PyTree], jax.Array] | None = None
    optimal_action: Callable[[PyTree], jax.Array] | None = None

    def reset(self, key: jax.Array, task: PyTree) -> PyTree:
        """Initial state of one episode of `task` (one slice of a family's params)."""

    def step(self, key: jax.Array, task: PyTree, state: PyTree, action: jax.Array):
        """`-> (next_state, reward [], done [] bool)`; `action` is `[act_dim]`."""

    def observe(self, task: PyTree, state: PyTree) -> jax.Array:
        """`-> obs [obs_dim]`."""


@struct.dataclass
class TaskFamily:
    """N tasks of one env.

    Attributes:
      params: pytree whose leaves have leading axis `[N]`; `params[i]` is what `Env.step` reads.
      descriptor: `[N, C]` normalized physical parameters (what a descriptor context sees).
      weights: `[N]` the task distribution rho (sums to 1).
      task_ids: `[N]` int32 index of each task in the family it was trained on (held-out tasks
        carry the index of their nearest training task, for the specialists' fallback).
      raw_descriptor: `[N, C]` the un-normalized physical parameters, for reports and plots.
      data: per-task data with leading `[N]` (behavior cloning's demonstrations, padded to a
        common length with a validity mask), or None.
      obs_mask, act_mask: `[N, obs_dim]` / `[N, act_dim]` 0/1 embeddings of each task's own
        spaces into the common padded ones (the lesson's phi_i maps) for families of several
        embodiments, else None. Padded action dims never reach the physics, loss or entropy.
      groups: for a family of several embodiments (`tasks.embodiment.EmbodimentEnv`), the number
        of tasks of each embodiment, tasks ordered by embodiment (static: each group is stepped
        as its own vmapped batch); None for one embodiment.
    """

    params: PyTree
    descriptor: jax.Array
    weights: jax.Array
    task_ids: jax.Array
    raw_descriptor: jax.Array
    descriptor_names: tuple[str, ...] = struct.field(pytree_node=False, default=())
    data: PyTree = None
    obs_mask: Any = None
    act_mask: Any = None
    groups: tuple[int, ...] | None = struct.field(pytree_node=False, default=None)

    @property
    def n_tasks(self) -> int:
        return int(self.descriptor.shape[0])

    def group_bounds(self) -> tuple[tuple[int, int], ...]:
        """`[start, stop)` of each embodiment's tasks (one group of all N tasks if `groups` is None)."""
        counts = (self.n_tasks,) if self.groups is None else self.groups
        edges = np.concatenate([[0], np.cumsum(counts)]).astype(int)
        return tuple((int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]))

    def embodiment(self) -> np.ndarray:
        """`[N]` int32 embodiment index of each task (all 0 for one embodiment)."""
        return np.repeat(np.arange(len(self.group_bounds())), [b - a for a, b in self.group_bounds()]).astype(np.int32)

    def _groups_of(self, idx) -> tuple[int, ...] | None:
        """`groups` of the sub-family `take(idx)` (empty groups kept, so each group still names its
        embodiment): the tasks must stay ordered by embodiment."""
        if self.groups is None:
            return None
        group = np.searchsorted(np.cumsum(self.groups), np.asarray(idx), side="right")
        if np.any(np.diff(group) < 0):
            raise ValueError(f"take: tasks {np.asarray(idx).tolist()} are not ordered by embodiment")
        return tuple(int(c) for c in np.bincount(group, minlength=len(self.groups)))

    def __getitem__(self, i) -> PyTree:
        """Params of task i (no leading axis)."""
        return jax.tree.map(lambda p: p[i], self.params)

    def take(self, idx) -> "TaskFamily":
        """Sub-family of the tasks `idx` (`[M]` ints); weights are renormalized. A family of
        several embodiments needs concrete indices ordered by embodiment."""
        groups = self._groups_of(idx)
        idx = idx if isinstance(idx, (np.ndarray, jax.Array)) else np.asarray(idx)  # numpy leaves need numpy indices
        w = self.weights[idx]
        return self.replace(
            params=jax.tree.map(lambda p: p[idx], self.params),
            descriptor=self.descriptor[idx],
            weights=w / jnp.sum(w),
            task_ids=self.task_ids[idx],
            raw_descriptor=self.raw_descriptor[idx],
            data=jax.tree.map(lambda d: d[idx], self.data),
            obs_mask=jax.tree.map(lambda m: m[idx], self.obs_mask),
            act_mask=jax.tree.map(lambda m: m[idx], self.act_mask),
            groups=groups,
        )

    def singletons(self) -> "TaskFamily":
        """`[N]`-stacked one-task families (leaves `[N, 1, ...]`): what vmapped specialists see."""
        expand = lambda x: x[:, None]
        return self.replace(
            params=jax.tree.map(expand, self.params),
            descriptor=expand(self.descriptor),
            weights=jnp.ones((self.n_tasks, 1), self.weights.dtype),
            task_ids=jnp.zeros((self.n_tasks, 1), jnp.int32),
            raw_descriptor=expand(self.raw_descriptor),
            data=jax.tree.map(expand, self.data),
            obs_mask=jax.tree.map(expand, self.obs_mask),
            act_mask=jax.tree.map(expand, self.act_mask),
            groups=None,
        )


def descriptor_scaling(reference) -> tuple[np.ndarray, np.ndarray]:
    """(loc `[C]`, scale `[C]`) float64 that `normalize_descriptor` standardizes with: the mean
    and std of the training tasks' raw descriptors `reference [N, C]`, scale 1 for a constant
    column (or N = 1). Deployment applies the same map to a robot's raw descriptor."""
    reference = np.asarray(reference, np.float64)
    scale = reference.std(axis=0)
    return reference.mean(axis=0), np.where(scale > 1e-8, scale, 1.0)


def normalize_descriptor(raw, reference) -> np.ndarray:
    """Standardize `raw [M, C]` with the mean/std of the training tasks' `reference [N, C]`
    (`descriptor_scaling`), so the descriptor stays finite. Host-side numpy: families are built
    once, before anything is compiled.
    """
    loc, scale = descriptor_scaling(reference)
    return ((np.asarray(raw, np.float64) - loc) / scale).astype(np.float32)


def nearest_task(raw, reference) -> np.ndarray:
    """`[M]` index of the training task (rows of `reference [N, C]`) nearest to each row of `raw`."""
    z_ref = normalize_descriptor(reference, reference)
    z = normalize_descriptor(raw, reference)
    d = np.sum((z[:, None, :] - z_ref[None, :, :]) ** 2, axis=-1)
    return np.argmin(d, axis=1).astype(np.int32)


def make_family(params: PyTree, raw, reference, task_ids, names) -> TaskFamily:
    """Assemble a uniform-weight family from per-task params and raw descriptors `[N, C]`."""
    n = np.shape(raw)[0]
    return TaskFamily(
        params=params,
        descriptor=normalize_descriptor(raw, reference),
        weights=np.full((n,), 1.0 / n, np.float32),
        task_ids=np.asarray(task_ids, np.int32),
        raw_descriptor=np.asarray(raw, np.float32),
        descriptor_names=tuple(names),
    )

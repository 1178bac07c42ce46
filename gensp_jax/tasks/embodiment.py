"""Several embodiments in one family: common padded spaces and per-embodiment vmapped groups.

The lesson's phi_i maps embed each robot's own observation and action spaces into common ones,
so that one generalist network acts for every embodiment. `PaddedEnv` is that embedding for one
embodiment: its observations are scattered into the common `[obs_dim]` vector (the slots
`obs_index`, zeros elsewhere) and only the first `inner.act_dim` entries of a common
`[act_dim]` action reach its physics, so padded action dimensions have no effect at all.

Models of different sizes cannot be vmapped together (MJX batches arrays of one shape), so an
`EmbodimentEnv` does not step lanes itself: the tasks of a family are ordered by embodiment
(`TaskFamily.groups` counts them) and every caller that vmaps over tasks or lanes runs each
embodiment's group as its own vmapped batch with that embodiment's `PaddedEnv`, inside the
same jitted program (`embodiment_groups`, `concat_groups`). An ordinary env is one group.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax.errors import ConfigError
from gensp_jax.tasks.base import Env, TaskFamily


@dataclasses.dataclass(frozen=True, eq=False)
class PaddedEnv(Env):
    """One embodiment `inner` in the common spaces `[obs_dim]`, `[act_dim]`: continuous actions,
    one embodiment, no closed-form optimum (`Env`'s defaults).

    obs_index: `[inner.obs_dim]` slot of each of `inner`'s observation entries in the common
    observation (entries with the same meaning share a slot across embodiments, e.g. joint j's
    angle). Task params are `inner`'s own (padded leaves are the env's business: it must read only
    its own part). Hashed by identity, like every env (jit's static arguments).
    """

    inner: Any
    obs_dim: int
    act_dim: int
    obs_index: tuple[int, ...]
    name: str = ""

    def __post_init__(self):
        idx = np.asarray(self.obs_index)
        if len(idx) != self.inner.obs_dim or len(set(idx.tolist())) != len(idx) or (
                len(idx) and (idx.min() < 0 or idx.max() >= self.obs_dim)):
            raise ValueError(f"obs_index: need {self.inner.obs_dim} distinct slots in [0, {self.obs_dim}), "
                             f"got {list(self.obs_index)}")
        if self.inner.act_dim > self.act_dim:
            raise ValueError(f"act_dim: the common action space ({self.act_dim}) is smaller than "
                             f"{self.name or 'an embodiment'}'s ({self.inner.act_dim})")

    @property
    def horizon(self) -> int:
        return self.inner.horizon

    @property
    def discount(self) -> float:
        return self.inner.discount

    @property
    def obs_mask(self) -> np.ndarray:
        """`[obs_dim]` 1 where this embodiment's observation lives."""
        return self._mask(self.obs_dim, self.obs_index)

    @property
    def act_mask(self) -> np.ndarray:
        """`[act_dim]` 1 on this embodiment's own action dimensions (the first `inner.act_dim`)."""
        return self._mask(self.act_dim, range(self.inner.act_dim))

    @staticmethod
    def _mask(dim: int, index) -> np.ndarray:
        mask = np.zeros(dim, np.float32)
        mask[list(index)] = 1.0
        return mask

    def embed_obs(self, obs: jax.Array) -> jax.Array:
        """`[..., inner.obs_dim]` -> `[..., obs_dim]` (the phi map; zeros in the other slots)."""
        common = jnp.zeros(obs.shape[:-1] + (self.obs_dim,), obs.dtype)
        return common.at[..., np.asarray(self.obs_index)].set(obs)

    def reset(self, key, task):
        return self.inner.reset(key, task)

    def step(self, key, task, state, action):
        return self.inner.step(key, task, state, action[: self.inner.act_dim])

    def observe(self, task, state):
        return self.embed_obs(self.inner.observe(task, state))


@dataclasses.dataclass(frozen=True, eq=False)
class EmbodimentEnv(Env):
    """The env of a family of several embodiments: `members[g]` (`PaddedEnv`s over the same
    common spaces, horizon and discount) plays the tasks of group g. It has the Env facts but
    steps nothing itself; see the module docstring. Continuous actions, no closed-form optimum."""

    members: tuple[PaddedEnv, ...] = dataclasses.field()  # required: `field()`, or it would default to `Env`'s None

    def __post_init__(self):
        first = self.members[0]
        for m in self.members[1:]:
            same = (m.obs_dim, m.act_dim, m.horizon, m.discount) == (first.obs_dim, first.act_dim, first.horizon,
                                                                    first.discount)
            if not same:
                raise ValueError("family: every embodiment needs the same common obs/act dims, horizon and discount")

    obs_dim = property(lambda self: self.members[0].obs_dim)
    act_dim = property(lambda self: self.members[0].act_dim)
    horizon = property(lambda self: self.members[0].horizon)
    discount = property(lambda self: self.members[0].discount)
    names = property(lambda self: tuple(m.name for m in self.members))

    def _grouped(self, *_):
        raise TypeError("EmbodimentEnv steps no lanes itself: run each embodiment group with its member env "
                        "(gensp_jax.tasks.embodiment.embodiment_groups)")

    reset = step = observe = _grouped


class Group(NamedTuple):
    """One embodiment's slice of a family: `members[index]` plays tasks `[start, stop)`."""

    index: int
    env: Env
    start: int
    stop: int


def embodiment_groups(env: Env, family: TaskFamily) -> tuple[Group, ...]:
    """The non-empty embodiment groups of `family` under `env` (one group for an ordinary env)."""
    members = env.members
    if members is None:
        return (Group(0, env, 0, family.n_tasks),)
    if family.groups is None or len(family.groups) != len(members):
        raise ConfigError("family", f"{len(members)} embodiments need TaskFamily.groups of {len(members)} counts, "
                         f"got {family.groups}")
    return tuple(Group(g, members[g], a, b) for g, (a, b) in enumerate(family.group_bounds()) if b > a)


def task_slice(tree, start: int, stop: int):
    """`tree`'s leaves sliced `[start:stop]` on their leading axis."""
    return jax.tree.map(lambda x: x[start:stop], tree)


def vmap_over_tasks(env: Env, family: TaskFamily, fn, *per_task):
    """`jax.vmap(fn(env_g))` over each embodiment group's slice of the `[N]`-leading trees
    `per_task`, concatenated back to `[N, ...]` (one group, one vmap, for an ordinary env)."""
    return concat_groups([jax.vmap(fn(g.env))(*(task_slice(t, g.start, g.stop) for t in per_task))
                          for g in embodiment_groups(env, family)])


def concat_groups(parts, axis: int = 0):
    """Concatenate per-group pytrees along `axis` (a single group is returned as is)."""
    if len(parts) == 1:
        return parts[0]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=axis), *parts)


def group_key(key, index: int, n_groups: int):
    """A key per group: `key` itself for a single group (ordinary envs draw what they always drew)."""
    return key if n_groups == 1 else jax.random.fold_in(key, index)

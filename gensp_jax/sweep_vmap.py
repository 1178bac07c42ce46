"""Sweeps in ONE compiled program: points that differ only in values that set no shape.

A sweep point is a config; points that share every static fact (env, network shapes, loop
lengths, episode counts) and differ only in traced values train together as one `jax.vmap`
over points. Pure functions here, no files; `experiment/loop.py` drives them.

- Seeds: the PRNG key `[P, 2]` of each point.
- Optimizer hyperparameters (`SweepValues`): lr, final lr fraction, clip norm `[P]`, traced
  leaves of a trainer rebuilt inside the trace (`TRACED_TRAINER_FIELDS`).
- Family data: any per-task parameter (the family pytree is an argument, `[P, N, ...]`).
- N up to N_max: `pad_family` appends ghost tasks with weight 0 (the task distribution is
  masked), so stratified lanes, losses and evaluation never touch them; the specialists'
  axis has N_max members of which a point uses its first N.
- The data budget n (behavior cloning): `train.bc.FlatDemos` holds a point's valid records in
  one flat array `[R]`, padded to the group's largest R, trained by `population.make_flat_bc`.
  At a fixed total budget R is the same for every N, so a sweep over N wastes nothing.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax.population import PopulationState
from gensp_jax.tasks.base import TaskFamily

# Trainer fields that only scale arithmetic (the optimizer's): they may differ within one program.
TRACED_TRAINER_FIELDS = ("lr", "lr_final_fraction", "max_grad_norm")


@struct.dataclass
class SweepValues:
    """Per-point traced hyperparameters, each `[]` (or `[P]` stacked over points)."""

    lr: jax.Array
    lr_final_fraction: jax.Array
    max_grad_norm: jax.Array

    @classmethod
    def of(cls, trainer_cfg) -> "SweepValues":
        return cls(**{k: np.float32(getattr(trainer_cfg, k)) for k in TRACED_TRAINER_FIELDS})

    def apply(self, trainer_cfg):
        """The trainer config with these (traced) values in place of its own."""
        return dataclasses.replace(trainer_cfg, **{k: getattr(self, k) for k in TRACED_TRAINER_FIELDS})


def stack(trees):
    """Stack pytrees of equal structure along a new leading axis (host numpy)."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def unstack(tree, i: int, n_tasks: int | None = None):
    """Point i of a stacked tree; with `n_tasks`, also the first n_tasks of the next axis."""
    if n_tasks is None:
        return jax.tree.map(lambda x: x[i], tree)
    return jax.tree.map(lambda x: x[i, :n_tasks], tree)


def unstack_state(states: PopulationState, i: int, n_tasks: int) -> PopulationState:
    """Point i's `PopulationState` with its own N specialists (the layout of a run alone)."""
    return states.replace(generalist=unstack(states.generalist, i),
                          specialists=unstack(states.specialists, i, n_tasks))


def pad_family(family: TaskFamily, n_max: int) -> TaskFamily:
    """`family` with ghost tasks appended up to `n_max`: copies of its last task (finite
    physics) with weight 0, their own task ids, and zero (masked) data. Every quantity of the
    first N tasks is unchanged, and rho-weighted sums ignore the ghosts."""
    n = family.n_tasks
    if n > n_max:
        raise ConfigError("family.n_tasks", f"{n} exceeds the padded size {n_max}")
    idx = np.concatenate([np.arange(n), np.full(n_max - n, n - 1)]).astype(np.int32)
    take = lambda x: np.asarray(x)[idx]
    ghost = np.arange(n_max) >= n
    zero_pad = lambda d: np.where(ghost.reshape((-1,) + (1,) * (np.ndim(d) - 1)), 0, take(d)).astype(np.asarray(d).dtype)
    return family.replace(
        params=jax.tree.map(take, family.params),
        descriptor=take(family.descriptor),
        weights=np.where(ghost, 0.0, take(family.weights)).astype(np.float32),
        task_ids=np.where(ghost, np.arange(n_max), take(family.task_ids)).astype(np.int32),
        raw_descriptor=take(family.raw_descriptor),
        data=jax.tree.map(zero_pad, family.data),
    )


def make_population_update(build_population, trainer_cfg):
    """`update(state, family, data, values)` of the standard population trainer, rebuilt inside
    the trace with the point's traced values (`build_population(trainer_cfg) -> Trainer`).
    `data` is unused (the family carries its own)."""

    def update(state, family, data, values: SweepValues):
        del data
        return build_population(values.apply(trainer_cfg)).update(state, family)

    return update


def make_sweep_chunk(update, length: int, finite=None):
    """`chunk(states, families, data, values) -> (states, metrics [P, length, ...])`: `length`
    updates of every point, vmapped over the leading point axis of all four arguments; with
    `finite` (e.g. `population.member_finite`), also `metrics["finite"]` `[P, ...]` of the
    states reached, as `population.make_chunk` gives one point."""

    def one(state, family, data, values):
        state, metrics = jax.lax.scan(lambda s, _: update(s, family, data, values), state, None, length=length)
        return state, metrics if finite is None else {**metrics, "finite": finite(state)}

    return jax.vmap(one)

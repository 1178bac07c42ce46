"""Generalist and specialists as two layouts of the same trainer, run in one program.

generalist: one parameter set; each lane draws task i ~ rho and sees context c_i.
specialists: parameters with a leading `[N]` axis; lane i uses params[i] and task i only:
`jax.vmap` of the very same `Trainer` over one-task families.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax.tasks.base import TaskFamily
from gensp_jax.tasks.embodiment import concat_groups, task_slice
from gensp_jax.train.base import Trainer, TrainState, strong_types, without_rollout

POPULATIONS = ("generalist", "specialists")


@struct.dataclass
class PopulationState:
    """generalist: a `TrainState`; specialists: a `TrainState` whose leaves lead with `[N]`."""

    generalist: TrainState
    specialists: TrainState


def vmap_trainer(trainer: Trainer, spmd_axis_name: str | None = None) -> Trainer:
    """The specialists' trainer: `trainer` vmapped over keys `[N, 2]` and `family.singletons()`
    (`act` stays the single-specialist policy: evaluation vmaps it itself).
    spmd_axis_name: the mesh axis the `[N]` axis is sharded over (`sharding.TASK_AXIS`), so the
    sharding constraints inside the trainer keep it there."""
    vmap = lambda f: jax.vmap(f, spmd_axis_name=spmd_axis_name)
    return Trainer(init=vmap(trainer.init), update=vmap(trainer.update), act=trainer.act)


def make_population(generalist: Trainer, specialist, spmd_axis_name: str | None = None) -> Trainer:
    """One `Trainer` over a `PopulationState`: both populations advance one update per call.

    `init(key, family)` splits the key into the generalist's and N specialists' keys (every leaf
    of its state strongly typed, `train.base.strong_types`);
    `update(state, family)` returns metrics `{"generalist": {...}, "specialists": {... [N]}}`.
    specialist: one specialist's `Trainer`, or for a family of several embodiments one per
    embodiment (`tasks.embodiment`): each group's specialists are that trainer vmapped over the
    group's tasks, all groups in the same program, their states stacked on one `[N]` axis.
    spmd_axis_name: see `vmap_trainer`.
    Trainers whose `parts` can update two populations together (PPO: one rollout over both
    populations' lanes, `ppo.collect_together`) do so for a family of one embodiment on one device.
    """
    per_group = (specialist,) if isinstance(specialist, Trainer) else tuple(specialist)
    vmapped = tuple(vmap_trainer(t, spmd_axis_name) for t in per_group)

    def groups(family: TaskFamily):
        bounds = family.group_bounds()
        if len(bounds) != len(vmapped):
            raise ConfigError("family", f"{len(bounds)} embodiment groups need as many specialist trainers, "
                             f"got {len(vmapped)}")
        return [(vmapped[g], a, b) for g, (a, b) in enumerate(bounds) if b > a]

    def init(key, family: TaskFamily) -> PopulationState:
        key_gen, key_spec = jax.random.split(key)
        keys_spec = jax.random.split(key_spec, family.n_tasks)
        singles = family.singletons()
        spec = concat_groups([t.init(keys_spec[a:b], task_slice(singles, a, b)) for t, a, b in groups(family)])
        # Strongly typed, as a restored checkpoint is: a resumed run has the same jit signature.
        return strong_types(PopulationState(generalist=generalist.init(key_gen, family), specialists=spec))

    def update(state: PopulationState, family: TaskFamily):
        together = None
        if len(per_group) == 1 and hasattr(generalist.parts, "update_with"):
            together = generalist.parts.update_with(per_group[0].parts, state.generalist, state.specialists, family)
        if together is not None:  # one rollout for both populations (PPO: ppo.collect_together)
            (gen, gen_metrics), (spec, spec_metrics) = together
        else:
            gen, gen_metrics = generalist.update(state.generalist, family)
            singles = family.singletons()
            parts = [t.update(task_slice(state.specialists, a, b), task_slice(singles, a, b))
                     for t, a, b in groups(family)]
            spec, spec_metrics = concat_groups([p[0] for p in parts]), concat_groups([p[1] for p in parts])
        return (PopulationState(generalist=gen, specialists=spec),
                {"generalist": gen_metrics, "specialists": spec_metrics})

    def act(state: PopulationState, obs, task_id, descriptor):
        return generalist.act(state.generalist, obs, task_id, descriptor)

    return Trainer(init=init, update=update, act=act)


def _all_finite(tree) -> jax.Array:
    flags = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(flags)) if flags else jnp.ones((), bool)


def member_finite(state: PopulationState) -> dict:
    """`{"generalist": [] bool, "specialists": [N] bool}`: whose train state (less the carried
    rollout's env states, which may hold anything after a termination) is free of NaN and inf."""
    state = without_rollout(state)
    return {"generalist": _all_finite(state.generalist),
            "specialists": jax.vmap(_all_finite)(state.specialists)}


def make_chunk(trainer: Trainer, length: int, finite=None):
    """`chunk(state, family) -> (state, metrics)`: `length` updates in one scan, their metrics
    stacked `[length, ...]`; with `finite` (e.g. `member_finite`), also `metrics["finite"] =
    finite(state reached)`, so the host sees a diverged member at the chunk it diverged in.
    Jit it once (donating the state) and call it repeatedly from the host loop."""

    def chunk(state, family):
        state, metrics = jax.lax.scan(lambda s, _: trainer.update(s, family), state, None, length=length)
        return state, metrics if finite is None else {**metrics, "finite": finite(state)}

    return chunk

"""Sweeps in ONE compiled program: points that differ only in values that set no shape.

A sweep point is a config; points that share every static fact (env, network shapes, loop
lengths, episode counts) and differ only in traced values train together as one `jax.vmap`
over points. Pure functions here, no files; `experiment/sweep.py` plans and drives them.

- Seeds: the PRNG key `[P, 2]` of each point.
- Optimizer hyperparameters (`SweepValues`): lr, final lr fraction, clip norm `[P]`, traced
  leaves of a trainer rebuilt inside the trace (`TRACED_TRAINER_FIELDS`).
- Family data: any per-task parameter (the family pytree is an argument, `[P, N, ...]`).
- N up to N_max: `pad_family` appends ghost tasks with weight 0 (the task distribution is
  masked), so stratified lanes, losses and evaluation never touch them; the specialists'
  axis has N_max members of which a point uses its first N.
- The data budget n (behavior cloning): `FlatDemos` holds a point's valid records in one flat
  array `[R]` (task index and mask per record), padded to the group's largest R. At a fixed
  total budget R is the same for every N, so a sweep over N wastes nothing on padding.

`make_flat_bc` is behavior cloning for both populations on flat records: the generalist's loss
is the mean over valid records (as `train.bc.bc_nll`); each specialist's is the mean over its
own task's records, computed for all specialists at once by gathering each record's
specialist parameters and summing per task (`jax.ops.segment_sum`), with the optimizer
vmapped over specialists (its clip and non-finite guard stay per specialist). Same numbers as
`vmap_trainer(make_bc)` on the dense `[N, M]` layout, up to float summation order.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax import evaluate as ev
from gensp_jax.oracles import lqr
from gensp_jax.policies.distributions import Categorical, Gaussian
from gensp_jax.policies.networks import PolicyConfig, head_penalty
from gensp_jax.population import PopulationState, make_population
from gensp_jax.tasks.base import Env, TaskFamily
from gensp_jax.train.base import TrainState, make_optimizer, nonfinite_flag
from gensp_jax.train.rollout import episode_return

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


@struct.dataclass
class FlatDemos:
    """A point's demonstrations as flat records: obs `[R, obs_dim]`, action `[R, act_dim]`
    (int32 `[R]` for discrete actions), task `[R]` int32 (index into the family), mask `[R]`."""

    obs: jax.Array
    action: jax.Array
    task: jax.Array
    mask: jax.Array


def stack(trees):
    """Stack pytrees of equal structure along a new leading axis (host numpy)."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def unstack(tree, i: int, n_tasks: int | None = None):
    """Point i of a stacked tree; with `n_tasks`, also the first n_tasks of the next axis."""
    if n_tasks is None:
        return jax.tree.map(lambda x: x[i], tree)
    return jax.tree.map(lambda x: x[i, :n_tasks], tree)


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


def flatten_demos(demos, n_records: int) -> FlatDemos:
    """Dense per-task `Demos [N, M]` -> the valid records, task-major, padded to `n_records`."""
    mask = np.asarray(demos.mask) > 0
    n, m = mask.shape
    task = np.broadcast_to(np.arange(n)[:, None], (n, m))[mask].astype(np.int32)
    r = task.shape[0]
    if r > n_records:
        raise ConfigError("trainer.demos_total", f"{r} records exceed the padded size {n_records}")
    pad = lambda x: np.concatenate([x, np.zeros((n_records - r,) + x.shape[1:], x.dtype)])
    return FlatDemos(obs=pad(np.asarray(demos.obs)[mask]), action=pad(np.asarray(demos.action)[mask]),
                     task=pad(task), mask=pad(np.ones((r,), np.float32)))


# ----------------------------------------------------------------------------- flat behavior cloning


def _bc_parts(env: Env, policy: PolicyConfig, n_max: int):
    n_actions = getattr(env, "n_actions", None)
    dist = Categorical(n_actions) if n_actions else Gaussian(env.act_dim)
    out_dim = n_actions or env.act_dim
    return dist, policy.build(out_dim, n_max), policy.build(out_dim, n_max, specialist=True)


def _optimizer(cfg, values: SweepValues):
    return make_optimizer(values.lr, cfg.lr_schedule, values.lr_final_fraction, cfg.updates,
                          values.max_grad_norm, cfg.max_consecutive_nonfinite)


def make_flat_bc(cfg, env: Env, policy: PolicyConfig, n_max: int):
    """Behavior cloning of both populations on `FlatDemos`, N_max specialists.

    Returns `(init, update)`: `init(key, family) -> PopulationState` (exactly
    `make_population(make_bc, make_bc)`'s init); `update(state, family, flat, values) ->
    (state, metrics)` with the metrics of `make_bc` (specialists' `[N_max]`).
    `cfg` is a `BCConfig` with `batch_size == 0` (full batch).
    """
    from gensp_jax.train import bc

    if cfg.batch_size:
        raise ValueError("trainer.batch_size: the flat sweep path clones on the full batch (0)")
    pop = make_population(bc.make_bc(cfg, env, policy, n_max), bc.make_bc(cfg, env, policy, n_max, True))
    dist, gen_net, spec_net = _bc_parts(env, policy, n_max)
    weight = policy.head_penalty

    def gen_loss(params, family: TaskFamily, flat: FlatDemos):
        out = gen_net.apply(params["actor"], flat.obs, family.task_ids[flat.task], family.descriptor[flat.task])
        nll = -dist.log_prob(out, flat.action, params.get("log_std"))
        return jnp.sum(nll * flat.mask) / jnp.maximum(jnp.sum(flat.mask), 1.0) + weight * head_penalty(params)

    def spec_losses(params, family: TaskFamily, flat: FlatDemos):
        def one(p, obs, action, desc):
            out = spec_net.apply(p["actor"], obs, jnp.zeros((), jnp.int32), desc)
            return -dist.log_prob(out, action, p.get("log_std"))

        per_record = jax.tree.map(lambda x: x[flat.task], params)
        nll = jax.vmap(one)(per_record, flat.obs, flat.action, family.descriptor[flat.task])
        total = jax.ops.segment_sum(nll * flat.mask, flat.task, n_max)
        count = jax.ops.segment_sum(flat.mask, flat.task, n_max)
        losses = total / jnp.maximum(count, 1.0) + weight * jax.vmap(head_penalty)(params)
        return jnp.sum(losses), losses

    def step(optimizer, state: TrainState, grads, extra):
        key, _ = jax.random.split(state.key)  # make_bc draws its batch key the same way
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": extra, "bc_loss": extra, "mean_return": jnp.zeros(()),
                   "grad_norm": optax.tree.norm(grads), "nonfinite": nonfinite_flag(opt_state)}
        return state.replace(params=params, opt_state=opt_state, key=key, step=state.step + 1), metrics

    def update(state: PopulationState, family: TaskFamily, flat: FlatDemos, values: SweepValues):
        optimizer = _optimizer(cfg, values)
        g = state.generalist
        loss, grads = jax.value_and_grad(gen_loss)(g.params, family, flat)
        gen, gen_metrics = step(optimizer, g, grads, loss)
        s = state.specialists
        (_, losses), grads = jax.value_and_grad(spec_losses, has_aux=True)(s.params, family, flat)
        spec, spec_metrics = jax.vmap(functools.partial(step, optimizer))(s, grads, losses)
        return (PopulationState(generalist=gen, specialists=spec),
                {"generalist": gen_metrics, "specialists": spec_metrics})

    return pop.init, update


def make_population_update(build_population, trainer_cfg):
    """`update(state, family, data, values)` of the standard population trainer, rebuilt inside
    the trace with the point's traced values (`build_population(trainer_cfg) -> Trainer`).
    `data` is unused (the family carries its own)."""

    def update(state, family, data, values: SweepValues):
        del data
        return build_population(values.apply(trainer_cfg)).update(state, family)

    return update


def make_sweep_chunk(update, length: int):
    """`chunk(states, families, data, values) -> (states, metrics [P, length, ...])`: `length`
    updates of every point, vmapped over the leading point axis of all four arguments."""

    def one(state, family, data, values):
        return jax.lax.scan(lambda s, _: update(s, family, data, values), state, None, length=length)

    return jax.vmap(one)


# ----------------------------------------------------------------------------- evaluation


@struct.dataclass
class EvalUnits:
    """U (point, task) pairs to evaluate. point `[U]`, task `[U]` (index into the point's eval
    family), spec `[U]` (which specialist plays it: the task itself on training tasks, the
    nearest training task on held-out ones), fold `[U]` (the task's index within its split: the
    episode keys are `split(fold_in(key, fold), E)`, as in `evaluate.task_returns`)."""

    point: jax.Array
    task: jax.Array
    spec: jax.Array
    fold: jax.Array


def unit_returns(env: Env, gen_act, spec_act, gen_states, spec_states, families: TaskFamily,
                 units: EvalUnits, key, episodes: int, linear: bool):
    """Returns `[U, E]` of the generalist, the specialists and (linear families) the Riccati
    optimum on common random numbers, and the exact J* `[U]` (linear), for every unit.

    gen_states lead with `[P]`, spec_states with `[P, N_max]`, families with `[P, K]`. Unit u
    reproduces `evaluate.task_returns` on task `units.task[u]` of point `units.point[u]`.
    """

    def one(p, i, s, fold):
        task = jax.tree.map(lambda x: x[p, i], families.params)
        tid, desc = families.task_ids[p, i], families.descriptor[p, i]
        keys = jax.random.split(jax.random.fold_in(key, fold), episodes)
        g_state = jax.tree.map(lambda x: x[p], gen_states)
        s_state = jax.tree.map(lambda x: x[p, s], spec_states)
        run = lambda act, tid_, k: episode_return(env, act, task, tid_, desc, k)
        G_gen = jax.vmap(lambda k: run(lambda o, t_, d_, t: gen_act(g_state, o, t_, d_), tid, k))(keys)
        zero = jnp.zeros((), jnp.int32)
        G_spec = jax.vmap(lambda k: run(lambda o, t_, d_, t: spec_act(s_state, o, t_, d_), zero, k))(keys)
        if not linear:
            return G_gen, G_spec, G_gen * 0.0, jnp.zeros(())
        sol = lqr.riccati(task, env.discount, env.horizon)
        G_opt = jax.vmap(lambda k: run(lambda o, t_, d_, t: ev.riccati_policy_fn(sol.K, o, t_, d_, t), tid, k))(keys)
        return G_gen, G_spec, G_opt, sol.J

    return jax.vmap(one)(units.point, units.task, units.spec, units.fold)

"""Generalist and specialists as two layouts of the same trainer, run in one program.

generalist: one parameter set; each lane draws task i ~ rho and sees context c_i.
specialists: parameters with a leading `[N]` axis; lane i uses params[i] and task i only:
`jax.vmap` of the very same `Trainer` over one-task families.

The population-level fusions: for trainers that declare their update in two halves
(`Trainer.parts`, PPO's `ppo.PPOParts`), both populations' lanes are played in one rollout
(`collect_together`) and their minibatch steps run in one loop (`learn_together`), with the
same keys and arithmetic as the two separate updates (`update_together`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax.sharding import is_unsharded, no_sharding
from gensp_jax.tasks.base import TaskFamily
from gensp_jax.tasks.embodiment import concat_groups, task_slice
from gensp_jax.policies.networks import head_penalty
from gensp_jax.train import bc
from gensp_jax.train.base import Trainer, TrainState, strong_types, without_rollout
from gensp_jax.train.ppo import Collector, Learner, PPOParts, Rollout, split_keys
from gensp_jax.train.rollout import lane_groups

DR_KEY = 0x0D2  # folded into a run's init key: the domain-randomization generalist's own key
HYBRID_KEY = 0x4B1  # folded into a run's init key: the hybrid's heads' own keys


POPULATIONS = ("generalist", "specialists", "dr_generalist", "hybrid")  # PopulationState's members, in order


@struct.dataclass
class PopulationState:
    """generalist: a `TrainState`; specialists: a `TrainState` whose leaves lead with `[N]`;
    dr_generalist: the domain-randomization generalist's `TrainState` (`populations.dr_generalist`)
    or None; hybrid: the hybrid's per-task `TrainState`s, leaves `[N]` like the specialists'
    (`populations.hybrid`), or None."""

    generalist: TrainState
    specialists: TrainState
    dr_generalist: TrainState | None = None
    hybrid: TrainState | None = None


ENCODER = "encoder"  # the shared encoder f_phi's submodule in a policy's params (`PolicyNet`)


def _actor(params):
    """The policy network's variables inside a trainer's params: PPO and BC keep them under
    "actor" (beside a critic, a log-std), differentiable rollouts are the net's own."""
    return params["actor"] if "actor" in params else params


def graft_encoder(heads: TrainState, generalist: TrainState) -> TrainState:
    """The hybrid's states (leaves `[N]`) with their policy's shared encoder replaced by the
    generalist's, broadcast over the N heads: the features every head reads are the trained
    generalist's f_phi (frozen: the hybrid's policy stops gradients at them, `PolicyNet`'s
    `freeze_encoder`)."""
    theirs = _actor(generalist.params)["params"][ENCODER]
    n = jax.tree.leaves(heads.step)[0].shape[0]
    tiled = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), theirs)
    params = jax.tree.map(lambda x: x, heads.params)  # a copy of the nesting, leaves shared
    _actor(params)["params"][ENCODER] = tiled
    return heads.replace(params=params)


def vmap_trainer(trainer: Trainer, spmd_axis_name: str | None = None) -> Trainer:
    """The specialists' trainer: `trainer` vmapped over keys `[N, 2]` and `family.singletons()`
    (`act` stays the single-specialist policy: evaluation vmaps it itself).
    spmd_axis_name: the mesh axis the `[N]` axis is sharded over (`sharding.TASK_AXIS`), so the
    sharding constraints inside the trainer keep it there."""
    vmap = lambda f: jax.vmap(f, spmd_axis_name=spmd_axis_name)
    return Trainer(init=vmap(trainer.init), update=vmap(trainer.update), act=trainer.act)


def make_population(generalist: Trainer, specialist, spmd_axis_name: str | None = None,
                    dr_generalist: Trainer | None = None, hybrid=None, main_updates: int = 0) -> Trainer:
    """One `Trainer` over a `PopulationState`: every population advances one update per call (with
    a hybrid: those of the call's phase, below).

    `init(key, family)` splits the key into the generalist's and N specialists' keys (every leaf
    of its state strongly typed, `train.base.strong_types`);
    `update(state, family)` returns metrics `{"generalist": {...}, "specialists": {... [N]}}`.
    specialist: one specialist's `Trainer`, or for a family of several embodiments one per
    embodiment (`tasks.embodiment`): each group's specialists are that trainer vmapped over the
    group's tasks, all groups in the same program, their states stacked on one `[N]` axis.
    spmd_axis_name: see `vmap_trainer`.
    dr_generalist: a third member (the domain-randomization generalist: a generalist's trainer on
    a `tasks.randomized.RandomizedEnv`), updated on the same family after the two (metrics
    `"dr_generalist"`); its key is folded from the init key, so the two populations' states are
    those of a run without it.
    Trainers that declare their update's halves (`Trainer.parts`) update both populations
    together (`update_together`) where that applies: one embodiment, one device.
    hybrid: the hybrid's per-task heads (`populations.hybrid`): a specialist's trainer whose
    policy stops gradients at its shared encoder (one per embodiment, like `specialist`), or
    None. With it an update is one of two phases, chosen in the program by the generalist's
    update count (`lax.cond`): below `main_updates` the populations above advance and the
    hybrid waits; from then on only the hybrid's heads train, each update reading the frozen
    generalist's encoder (`graft_encoder`). The inactive phase's metrics are zeros (the host
    loop reads each phase's own); the hybrid's keys are folded from the init key, so the other
    members' states are those of a run without it.
    """
    per_group = (specialist,) if isinstance(specialist, Trainer) else tuple(specialist)
    vmapped = tuple(vmap_trainer(t, spmd_axis_name) for t in per_group)
    if hybrid is not None and main_updates <= 0:
        raise ValueError(f"main_updates: the hybrid's heads train after the first phase's updates, got {main_updates}")
    heads = None if hybrid is None else tuple(vmap_trainer(t, spmd_axis_name) for t in (
        (hybrid,) if isinstance(hybrid, Trainer) else tuple(hybrid)))

    def groups(family: TaskFamily, trainers=vmapped):
        bounds = family.group_bounds()
        if len(bounds) != len(trainers):
            raise ConfigError("family", f"{len(bounds)} embodiment groups need as many specialist trainers, "
                             f"got {len(trainers)}")
        return [(trainers[g], a, b) for g, (a, b) in enumerate(bounds) if b > a]

    def per_task_init(trainers, key, family: TaskFamily):
        keys = jax.random.split(key, family.n_tasks)
        singles = family.singletons()
        return concat_groups([t.init(keys[a:b], task_slice(singles, a, b)) for t, a, b in groups(family, trainers)])

    def per_task_update(trainers, states, family: TaskFamily):
        singles = family.singletons()
        parts = [t.update(task_slice(states, a, b), task_slice(singles, a, b)) for t, a, b in groups(family, trainers)]
        return concat_groups([p[0] for p in parts]), concat_groups([p[1] for p in parts])

    def init(key, family: TaskFamily) -> PopulationState:
        key_gen, key_spec = jax.random.split(key)
        spec = per_task_init(vmapped, key_spec, family)
        dr = None if dr_generalist is None else dr_generalist.init(jax.random.fold_in(key, DR_KEY), family)
        hyb = None if heads is None else per_task_init(heads, jax.random.fold_in(key, HYBRID_KEY), family)
        # Strongly typed, as a restored checkpoint is: a resumed run has the same jit signature.
        return strong_types(PopulationState(generalist=generalist.init(key_gen, family), specialists=spec,
                                            dr_generalist=dr, hybrid=hyb))

    def update(state: PopulationState, family: TaskFamily):
        if heads is None:
            return first_phase(state, family)
        # Each phase jitted on its own: the other branch's zero metrics take its shapes from the
        # trace cache (`eval_shape` of the same jitted function traces it once).
        first, second = jax.jit(first_phase), jax.jit(hybrid_phase)
        zeros = lambda fn: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(fn, state, family)[1])

        def run_first(s):
            s, m = first(s, family)
            return s, {**m, "hybrid": zeros(second)["hybrid"]}

        def run_second(s):
            s, m = second(s, family)
            return s, {**zeros(first), **m}

        return jax.lax.cond(state.generalist.step < main_updates, run_first, run_second, state)

    def hybrid_phase(state: PopulationState, family: TaskFamily):
        hyb, metrics = per_task_update(heads, graft_encoder(state.hybrid, state.generalist), family)
        return state.replace(hybrid=hyb), {"hybrid": metrics}

    def first_phase(state: PopulationState, family: TaskFamily):
        together = None
        if len(per_group) == 1 and generalist.parts is not None and per_group[0].parts is not None:
            together = update_together(generalist.parts, per_group[0].parts, state.generalist, state.specialists,
                                       family)
        if together is not None:  # one rollout for both populations
            (gen, gen_metrics), (spec, spec_metrics) = together
        else:
            gen, gen_metrics = generalist.update(state.generalist, family)
            spec, spec_metrics = per_task_update(vmapped, state.specialists, family)
        metrics = {"generalist": gen_metrics, "specialists": spec_metrics}
        dr = state.dr_generalist
        if dr_generalist is not None:
            dr, metrics["dr_generalist"] = dr_generalist.update(dr, family)
        return state.replace(generalist=gen, specialists=spec, dr_generalist=dr), metrics

    def act(state: PopulationState, obs, task_id, descriptor):
        return generalist.act(state.generalist, obs, task_id, descriptor)

    return Trainer(init=init, update=update, act=act)


def update_together(gen: PPOParts, spec: PPOParts, gen_state: TrainState, spec_state: TrainState,
                    family: TaskFamily):
    """Both populations' update (the generalist's `gen`, the N specialists' `spec`, vmapped; state
    leaves of `spec_state` lead with `[N]`) with one rollout (`collect_together`) and, where their
    epochs and minibatches match, one loop of minibatch steps (`learn_together`) -> ((gen state,
    metrics), (specialists' states, metrics `[N]`)); None where that does not apply (several
    embodiments, a mesh of several devices, other envs), so the caller updates them one after
    the other."""
    c_gen, c_spec = gen.collector, spec.collector
    if not (c_gen.env is c_spec.env and c_gen.length == c_spec.length and is_unsharded(c_gen.shard)
            and is_unsharded(c_spec.shard) and len(lane_groups(c_gen.env, family, c_gen.episodes)) == 1):
        return None
    keys_gen, keys_spec = split_keys(gen_state), jax.vmap(split_keys)(spec_state)
    collected_gen, collected_spec = collect_together(c_gen, c_spec, gen_state, spec_state, family,
                                                     keys_gen[1], keys_spec[:, 1])
    mine, theirs = gen.learning, spec.learning
    if (mine.cfg.epochs, mine.cfg.minibatches) == (theirs.cfg.epochs, theirs.cfg.minibatches):
        return learn_together(mine, theirs, gen_state, spec_state, family, collected_gen, collected_spec,
                              keys_gen, keys_spec)
    return (mine.learn(gen_state, family, collected_gen, keys_gen),
            jax.vmap(theirs.learn)(spec_state, family.singletons(), collected_spec, keys_spec))


def learn_together(gen: Learner, spec: Learner, gen_state: TrainState, spec_state: TrainState,
                   family: TaskFamily, collected_gen: Rollout, collected_spec: Rollout, keys_gen, keys_spec):
    """The generalist's `learn` and the N specialists' vmapped `learn` (state leaves, rollouts and
    `keys_spec` lead with `[N]`; specialist i on `family.singletons()` i) with both populations'
    minibatch steps in one scan: epochs x minibatches loop iterations instead of twice that, and
    on a GPU, where a small network's step is bound by kernel launches, XLA can fuse the two
    steps' independent kernels. Same keys and arithmetic as the two separate calls.
    -> ((gen state, metrics), (specialists' states, metrics `[N]`))."""
    singles = family.singletons()
    in_g = gen.prepare(gen_state, family, collected_gen, keys_gen)
    in_s = jax.vmap(spec.prepare)(spec_state, singles, collected_spec, keys_spec)
    lead = lambda tree, axis: jax.tree.map(lambda x: jnp.moveaxis(x, axis, 0), tree)
    step_spec = jax.vmap(spec.minibatch)

    def epoch(carry, keys):
        batches_g, mb_g = gen.epoch_batches(in_g, keys[0])
        batches_s, mb_s = jax.vmap(spec.epoch_batches)(in_s, keys[1])  # [N, M, ...]

        def step(carry, x):
            carry_g, stats_g = gen.minibatch(carry[0], x[0], x[1], family, in_g.alpha)
            carry_s, stats_s = step_spec(carry[1], x[2], x[3], singles, in_s.alpha)
            return (carry_g, carry_s), (stats_g, stats_s)

        return jax.lax.scan(step, carry, (batches_g, mb_g, lead(batches_s, 1), lead(mb_s, 1)))

    init = ((gen_state.params, gen_state.opt_state), (spec_state.params, spec_state.opt_state))
    ((params_g, opt_g), (params_s, opt_s)), (stats_g, stats_s) = jax.lax.scan(
        epoch, init, (in_g.epoch_keys, lead(in_s.epoch_keys, 1)))
    return (gen.finish(gen_state, collected_gen, in_g, keys_gen, params_g, opt_g, stats_g),
            jax.vmap(spec.finish)(spec_state, collected_spec, in_s, keys_spec, params_s, opt_s, lead(stats_s, 2)))


def collect_together(gen: Collector, spec: Collector, gen_state: TrainState, spec_state: TrainState,
                     family: TaskFamily, key_gen, keys_spec):
    """`gen.collect` of the generalist and `vmap(spec.collect)` of the N specialists (state
    leaves and `keys_spec` lead with `[N]`, specialist i on `family.singletons()` i) in one
    scan over time, with one `env.step` over all their lanes per step: on a GPU the physics step
    is bound by kernel launches, not lanes, so this halves the rollout's time. The loop carries
    all lanes' env states as one batch (the generalist's lanes first), observes them once per
    step and splits only the observations, rewards and dones per population. Same keys, so the
    same episodes as the two separate rollouts. -> (gen's Rollout, the specialists' with leaves
    `[N, ...]`)."""
    env, singles = gen.env, family.singletons()
    groups_g = lane_groups(env, family, gen.episodes)
    groups_s = lane_groups(env, family.take(np.arange(1)), spec.episodes)
    (g,), (g_spec,) = groups_g, groups_s
    seg_g = gen.open(groups_g, family, key_gen, gen_state.rollout)
    seg_s = jax.vmap(lambda f, k, c: spec.open(groups_s, f, k, c))(singles, keys_spec, spec_state.rollout)
    (lanes_g,), (lanes_s,) = seg_g.lanes, seg_s.lanes
    n, per = keys_spec.shape[0], spec.episodes
    flat = lambda tree: jax.tree.map(lambda x: x.reshape((n * per,) + x.shape[2:]), tree)
    cat = lambda a, b: jax.tree.map(lambda x, y: jnp.concatenate([x, y]), a, flat(b))
    head = lambda tree: jax.tree.map(lambda x: x[:gen.episodes], tree)
    tail = lambda tree: jax.tree.map(lambda x: x[gen.episodes:].reshape((n, per) + x.shape[1:]), tree)
    lane_all = cat(lanes_g.lane, lanes_s.lane)
    decide_spec = jax.vmap(lambda p, a, lanes, o, k, t: spec.decide(g_spec, 1, no_sharding, p, a, lanes, o, k, t))
    advance_spec = jax.vmap(lambda c, a, r, d: spec.advance(c, a, r, d, env.discount))

    def step(carry, inputs):  # carry: all lanes' env states, then each population's `start_carry`
        state, carry_g, carry_s = carry
        key_g, key_s, t_g, t_s = inputs
        raw_obs = jax.vmap(env.observe)(lane_all, state)
        act_g = gen.decide(g, 1, no_sharding, gen_state.params, gen_state.aux, lanes_g, head(raw_obs), key_g, t_g)
        act_s = decide_spec(spec_state.params, spec_state.aux, lanes_s, tail(raw_obs), key_s, t_s)
        state, reward, done = jax.vmap(env.step)(cat(act_g.env_keys, act_s.env_keys), lane_all, state,
                                                 cat(gen.dist.postprocess(act_g.u), spec.dist.postprocess(act_s.u)))
        carry_g, out_g = gen.advance(carry_g, act_g, *head((reward, done)), env.discount)
        carry_s, out_s = advance_spec(carry_s, act_s, *tail((reward, done)))
        return (state, carry_g, carry_s), (out_g, out_s)

    # Split per population at each step, every env state leaf would be a concatenation and two
    # slices per step (capped `inverted_pendulum` on the CPU: 157 of the loop body's 292 ops).
    init = (cat(seg_g.states[0], seg_s.states[0]), gen.start_carry(seg_g.alive, seg_g.t0),
            jax.vmap(spec.start_carry)(seg_s.alive, seg_s.t0))
    keys_g, ts_g = gen.step_inputs(seg_g.key_steps, seg_g.t0)
    keys_s, ts_s = jax.vmap(spec.step_inputs)(seg_s.key_steps, seg_s.t0)  # [N, T]
    xs = (keys_g, jnp.swapaxes(keys_s, 0, 1), ts_g, jnp.swapaxes(ts_s, 0, 1))
    (end, (_, end_alive_g), (_, end_alive_s)), ((traj_g, disc_g), (traj_s, disc_s)) = jax.lax.scan(step, init, xs)
    end_g, end_s = head(end), tail(end)
    traj_s, disc_s = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), (traj_s, disc_s))  # [N, T, L_spec, ...]
    out_g = gen.close(groups_g, gen_state.params, gen_state.aux, family, seg_g,
                      [(traj_g, disc_g, end_g, end_alive_g)], gen_state.rollout)
    close_spec = lambda p, a, f, seg, tr, d, st, al, c: spec.close(groups_s, p, a, f, seg, [(tr, d, st, al)], c)
    out_s = jax.vmap(close_spec)(spec_state.params, spec_state.aux, singles, seg_s, traj_s, disc_s, end_s,
                                 end_alive_s, spec_state.rollout)
    restart_s = jax.vmap(lambda f, seg, r: spec.restart_ended(groups_s, f, seg, r))
    return (gen.next_segment(out_g, lambda r: gen.restart_ended(groups_g, family, seg_g, r)),
            spec.next_segment(out_s, lambda r: restart_s(singles, seg_s, r)))


def make_flat_bc(cfg, env, policy, n_max: int):
    """Behavior cloning of both populations on one point's `bc.FlatDemos` (a sweep group's
    layout: a data budget padded as flat records, N_max specialists).

    Returns `(init, update)`: `init(key, family) -> PopulationState` (exactly
    `make_population(make_bc, make_bc)`'s init); `update(state, family, flat, values) ->
    (state, metrics)` with the metrics of `make_bc` (specialists' `[N_max]`); `values` holds the
    point's (traced) lr, lr_final_fraction and max_grad_norm. The generalist's loss is the mean
    over valid records (as `bc.bc_nll`); each specialist's is the mean over its own task's
    records, for all specialists at once by gathering each record's specialist parameters and
    summing per task (`jax.ops.segment_sum`), the optimizer vmapped over specialists (its clip
    and non-finite guard stay per specialist): `make_bc`'s numbers on the dense `[N, M]`
    layout, up to float summation order. `cfg`: a `BCConfig` with `batch_size == 0`.
    """
    if cfg.batch_size:
        raise ConfigError("trainer.batch_size", "the flat sweep path clones on the full batch (0)")
    pop = make_population(bc.make_bc(cfg, env, policy, n_max), bc.make_bc(cfg, env, policy, n_max, True))
    dist, out_dim = bc.bc_distribution(env)
    gen_net, spec_net = policy.build(out_dim, n_max), policy.build(out_dim, n_max, specialist=True)
    weight = policy.head_penalty

    def gen_loss(params, family: TaskFamily, flat):
        out = gen_net.apply(params["actor"], flat.obs, family.task_ids[flat.task], family.descriptor[flat.task])
        nll = -dist.log_prob(out, flat.action, params.get("log_std"))
        return jnp.sum(nll * flat.mask) / jnp.maximum(jnp.sum(flat.mask), 1.0) + weight * head_penalty(params)

    def spec_losses(params, family: TaskFamily, flat):
        def one(p, obs, action, desc):
            out = spec_net.apply(p["actor"], obs, jnp.zeros((), jnp.int32), desc)
            return -dist.log_prob(out, action, p.get("log_std"))

        per_record = jax.tree.map(lambda x: x[flat.task], params)
        nll = jax.vmap(one)(per_record, flat.obs, flat.action, family.descriptor[flat.task])
        total = jax.ops.segment_sum(nll * flat.mask, flat.task, n_max)
        count = jax.ops.segment_sum(flat.mask, flat.task, n_max)
        losses = total / jnp.maximum(count, 1.0) + weight * jax.vmap(head_penalty)(params)
        return jnp.sum(losses), losses

    def step(optimizer, state: TrainState, grads, loss):
        key, _ = jax.random.split(state.key)  # make_bc draws its batch key the same way
        return bc.bc_step(optimizer, state, key, loss, grads)

    def update(state: PopulationState, family: TaskFamily, flat, values):
        optimizer = bc.bc_optimizer(cfg, values.lr, values.lr_final_fraction, values.max_grad_norm)
        loss, grads = jax.value_and_grad(gen_loss)(state.generalist.params, family, flat)
        gen, gen_metrics = step(optimizer, state.generalist, grads, loss)
        (_, losses), grads = jax.value_and_grad(spec_losses, has_aux=True)(state.specialists.params, family, flat)
        spec, spec_metrics = jax.vmap(functools.partial(step, optimizer))(state.specialists, grads, losses)
        return (PopulationState(generalist=gen, specialists=spec),
                {"generalist": gen_metrics, "specialists": spec_metrics})

    return pop.init, update


def _all_finite(tree) -> jax.Array:
    flags = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(flags)) if flags else jnp.ones((), bool)


def hybrid_trained(state: PopulationState) -> bool:
    """Whether `state` holds a hybrid whose heads have trained (their phase starts after the
    first phase's updates: a checkpoint before it holds untrained heads)."""
    return state.hybrid is not None and bool(np.any(np.asarray(state.hybrid.step) > 0))


def member_finite(state: PopulationState) -> dict:
    """`{"generalist": [] bool, "specialists": [N] bool}` (and `"dr_generalist": [] bool`,
    `"hybrid": [N] bool`): whose train state (less the carried rollout's env states, which may
    hold anything after a termination) is free of NaN and inf."""
    state = without_rollout(state)
    out = {"generalist": _all_finite(state.generalist), "specialists": jax.vmap(_all_finite)(state.specialists)}
    if state.dr_generalist is not None:
        out["dr_generalist"] = _all_finite(state.dr_generalist)
    if state.hybrid is not None:
        out["hybrid"] = jax.vmap(_all_finite)(state.hybrid)
    return out


def make_chunk(trainer: Trainer, length: int, finite=None):
    """`chunk(state, family) -> (state, metrics)`: `length` updates in one scan, their metrics
    stacked `[length, ...]`; with `finite` (e.g. `member_finite`), also `metrics["finite"] =
    finite(state reached)`, so the host sees a diverged member at the chunk it diverged in.
    Jit it once (donating the state) and call it repeatedly from the host loop."""

    def chunk(state, family):
        state, metrics = jax.lax.scan(lambda s, _: trainer.update(s, family), state, None, length=length)
        return state, metrics if finite is None else {**metrics, "finite": finite(state)}

    return chunk

"""Trainer contract shared by every algorithm: pure `init` / `update` on a typed `TrainState`."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from gensp_jax.tasks.base import Env, TaskFamily


@struct.dataclass
class TrainState:
    """Everything an update reads and writes, so a checkpoint of it resumes exactly.

    params: the policy's (flax) params; opt_state: optax state; key: `[2]` uint32 PRNG key;
    step: `[]` int32 updates done; aux: algorithm state beside the params that acting needs
    (PPO's observation-normalizer statistics), or None; rollout: the environments' state
    carried from one update to the next (PPO with `unroll_length`: `ppo.collect.RolloutCarry`), or None.
    """

    params: Any
    opt_state: Any
    key: jax.Array
    step: jax.Array
    aux: Any = None
    rollout: Any = None


class Trainer(NamedTuple):
    """`init(key, family) -> TrainState`; `update(state, family) -> (state, metrics dict)`;
    `act(state, obs [obs_dim], task_id [], descriptor [C]) -> action`: the deterministic policy
    that evaluation and deployment run (the mean action of a Gaussian, the argmax of logits).
    `act` reads only `state.params` and `state.aux`.
    `parts`: the trainer's declared update in two halves, rollout then learning, which
    `population.make_population` runs for a generalist and its specialists together (one rollout
    over both populations' lanes, one loop of their minibatch steps): `train.ppo.PPOParts`
    (named, not imported: `train.ppo` builds on this module) for PPO and BC+RL; None for trainers
    whose update does not split so (they are updated one population after the other)."""

    init: Callable[[jax.Array, TaskFamily], TrainState]
    update: Callable[[TrainState, TaskFamily], tuple[TrainState, dict]]
    act: Callable[..., jax.Array]
    parts: Any = None  # a `train.ppo.PPOParts` or None (see above)


def policy_state(state: TrainState | None) -> TrainState | None:
    """What acting needs of a state (params, aux): drop the optimizer state and the carried
    rollout before gathering (None, a member not trained, stays None)."""
    return None if state is None else state.replace(opt_state=None, rollout=None)


def without_rollout(tree):
    """`tree` with every `TrainState`'s carried rollout dropped: env states of lanes whose
    episode terminated may hold anything until they restart."""
    is_state = lambda x: isinstance(x, TrainState)
    return jax.tree.map(lambda x: x.replace(rollout=None) if is_state(x) else x, tree, is_leaf=is_state)


def strong_types(tree):
    """`tree` with every leaf a strongly typed array of its own dtype. A Python scalar or a
    weak-typed array in a train state (brax's `std_eps`, a `jnp.full` of a float) is a different
    jit signature from the strongly typed array orbax restores it as, so a resumed run would
    trace and compile its chunk again (and miss the program cache). `make_population`'s init
    applies it to every trainer's state."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.asarray(x).dtype), tree)


def init_policy_params(net: nn.Module, key, env: Env, family: TaskFamily):
    """Initialize `net` on one dummy observation of the family's shapes."""
    obs = jnp.zeros((env.obs_dim,), jnp.float32)
    return net.init(key, obs, jnp.zeros((), jnp.int32), family.descriptor[0])


def make_optimizer(lr: float, schedule: str, final_fraction: float, total_steps: int,
                   max_grad_norm: float, max_consecutive_nonfinite: int) -> optax.GradientTransformation:
    """Global-norm clip, then Adam (constant or cosine-decayed learning rate over `total_steps`
    optimizer steps); steps with non-finite gradients are skipped and counted
    (`skip_nonfinite`)."""
    if schedule == "cosine":
        lr = optax.cosine_decay_schedule(lr, total_steps, alpha=final_fraction)
    inner = optax.chain(clip_by_global_norm(max_grad_norm), optax.adam(lr))
    return skip_nonfinite(inner, max_consecutive_nonfinite)


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformation:
    """`optax.clip_by_global_norm`, also where the squared norm overflows float32 although every
    gradient is finite. There optax's clip divides by an infinite norm and every update becomes
    0: a policy whose first rollouts grow like |a|^H (|a| = 1.2, H = 200: 7e15) never moves.
    Such steps are clipped by the norm of g / max|g| instead (the same direction, norm
    `max_norm`); every other step is optax's, bit for bit."""
    plain = optax.clip_by_global_norm(max_norm)

    def update(updates, state, params=None):
        clipped, state = plain.update(updates, state, params)
        leaves = jax.tree.leaves(updates)
        scale = jnp.max(jnp.stack([jnp.max(jnp.abs(x)) for x in leaves]))
        unit = jnp.sqrt(sum(jnp.sum(jnp.square(x / scale)) for x in leaves))  # |g| / max|g|, in [1, sqrt(size)]
        overflowed = ~jnp.isfinite(optax.tree.norm(updates, squared=True)) & jnp.isfinite(scale)
        rescued = jax.tree.map(lambda x: (x / scale) / unit * max_norm, updates)
        return optax.tree.where(overflowed, rescued, clipped), state

    return optax.GradientTransformation(optax.init_empty_state, update)


def skip_nonfinite(inner: optax.GradientTransformation, max_consecutive: int) -> optax.GradientTransformation:
    """`optax.apply_if_finite`'s rule with its state (`optax.ApplyIfFiniteState`, so
    `nonfinite_flag` and checkpoints read the same): a step whose gradients hold a NaN or an
    inf changes nothing and is counted, until `max_consecutive` in a row, after which steps
    apply again. The choice is a `jnp.where` per leaf instead of optax's `lax.cond`. Outside
    vmap (a generalist's step) that cond is an XLA conditional once per optimizer step, which
    on a GPU can read its predicate on the host and copy its operands (jax-ml/jax#5986: cond
    inside scan much slower on GPU); a select is one more fused elementwise op. The inner
    update runs either way (a finite step runs it too), so the arithmetic is the same."""

    def init(params):
        return optax.ApplyIfFiniteState(notfinite_count=jnp.zeros([], jnp.int32),
                                        last_finite=jnp.array(True, jnp.bool_),
                                        total_notfinite=jnp.zeros([], jnp.int32), inner_state=inner.init(params))

    def update(updates, state, params=None):
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(updates)]))
        count = jnp.where(finite, 0, optax.safe_increment(state.notfinite_count))
        apply = finite | (count > max_consecutive)
        new_updates, new_inner = inner.update(updates, state.inner_state, params)
        return optax.tree.where(apply, new_updates, optax.tree.zeros_like(updates)), optax.ApplyIfFiniteState(
            notfinite_count=count, last_finite=finite,
            total_notfinite=jnp.where(finite, state.total_notfinite, optax.safe_increment(state.total_notfinite)),
            inner_state=optax.tree.where(apply, new_inner, state.inner_state))

    return optax.GradientTransformation(init, update)


def nonfinite_flag(opt_state) -> jax.Array:
    """1.0 if the last optimizer step was skipped for non-finite gradients (`skip_nonfinite`)."""
    return 1.0 - opt_state.last_finite.astype(jnp.float32)


def per_task_mean(values: jax.Array, tasks: jax.Array, n_tasks: int) -> jax.Array:
    """`[n_tasks]` mean of the lanes' `values [L]` by their task index `tasks [L]`, skipping NaN
    (PPO's segments before a lane's first finished episode); NaN for a task without a value."""
    valid = jnp.isfinite(values)
    # A one-hot product, not a scatter (`segment_sum`): N is small, and XLA compiles a vmapped
    # scatter far more slowly (the PPO population's compile +20% on the CPU).
    member = (tasks[:, None] == jnp.arange(n_tasks)).astype(values.dtype)  # [L, N]
    sums = jnp.matmul(jnp.where(valid, values, 0.0), member, precision="highest")  # no TF32 on GPUs
    counts = jnp.matmul(valid.astype(values.dtype), member, precision="highest")
    return jnp.where(counts > 0, sums / jnp.maximum(counts, 1), jnp.nan)

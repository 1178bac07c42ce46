"""PPO inside jit, for one parameter set and a task distribution (specialists: vmap it).

One update = collect `episodes` full episodes (`lax.scan` over time, lanes drawing tasks like
the differentiable-rollout trainer), or with `unroll_length` the next steps of episodes carried
between updates (bootstrapped from the critic) -> `compute_gae` -> `epochs` passes of
`minibatches` clipped-surrogate steps (`lax.scan` over both). BC+RL's extra term: `bc.py`.
Modules: `config` (PPOConfig), `losses` (pure), `networks` (actor-critic, normalizers),
`collect` (Collector), `learn` (Learner); here the factory `make_ppo` and `PPOParts`, the
update's halves a trainer declares (`Trainer.parts`) for `population.py`'s fusions.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from gensp_jax.errors import ConfigError
from gensp_jax.policies.networks import PolicyConfig
from gensp_jax.sharding import no_sharding
from gensp_jax.tasks.base import Env, TaskFamily
from gensp_jax.train.base import Trainer, TrainState, make_optimizer
from gensp_jax.train.ppo.collect import Collector, Rollout, RolloutCarry, Transition
from gensp_jax.train.ppo.config import ADV_NORMS, LOG_STDS, PPOConfig
from gensp_jax.train.ppo.learn import LearnInputs, Learner, split_keys
from gensp_jax.train.ppo.losses import compute_gae, normalize_advantages, ppo_loss
from gensp_jax.train.ppo.networks import MovingStats, PPOAux, distribution_for, make_networks, obs_stats

__all__ = ["ADV_NORMS", "LOG_STDS", "PPOConfig", "PPOParts", "make_ppo", "compute_gae", "normalize_advantages",
           "ppo_loss", "make_networks", "distribution_for", "MovingStats", "PPOAux", "Collector", "Rollout",
           "RolloutCarry", "Transition", "Learner", "LearnInputs", "split_keys"]


class PPOParts(NamedTuple):
    """A PPO trainer's update in two halves (`Trainer.parts`): `collector.collect(params, aux,
    family, split_keys(state)[1], state.rollout)`, then `learning.learn(state, family, collected,
    split_keys(state))`."""

    collector: Collector
    learning: Learner


def make_ppo(cfg: PPOConfig, env: Env, policy: PolicyConfig, n_tasks: int, episodes: int,
             specialist: bool = False, bc=None, shard_lanes=no_sharding,
             optimizer: optax.GradientTransformation | None = None) -> Trainer:
    """PPO `Trainer` over `episodes` lanes per update. `bc(apply, dist) -> bc.BCTerm` adds the
    behavior-cloning loss for BC+RL. Each of the `episodes` lanes plays `cfg.unroll_length`
    steps per update (0: a whole episode). Metrics per update: loss, mean_return (the mean of
    `Rollout.returns`), value_loss, entropy, approx_kl, clip_frac, grad_norm, nonfinite (skipped
    optimizer steps).
    shard_lanes: `sharding.LaneSharding` placing the lanes and each minibatch's samples on a
    device mesh (default: none).
    optimizer: an optax transformation in place of `make_optimizer`'s from `cfg`; its state is
    an `optax.ApplyIfFiniteState` (`skip_nonfinite(...)` or `optax.apply_if_finite(...)`), which
    the `nonfinite` metric reads."""
    init_net, apply, dist = make_networks(policy, env, n_tasks, specialist, cfg)
    if optimizer is None:
        optimizer = make_optimizer(cfg.lr, cfg.lr_schedule, cfg.lr_final_fraction,
                                   cfg.updates * cfg.epochs * cfg.minibatches, cfg.max_grad_norm,
                                   cfg.max_consecutive_nonfinite)
    if cfg.unroll_length < 0 or (cfg.unroll_length and env.horizon % cfg.unroll_length):
        raise ConfigError("trainer.unroll_length", f"{cfg.unroll_length} must be 0 (whole episodes) or divide "
                         f"the horizon {env.horizon}")
    collector = Collector(env, apply, dist, episodes, cfg, shard_lanes)
    length = collector.length
    if (length * episodes) % cfg.minibatches:
        raise ConfigError("trainer.minibatches", f"{cfg.minibatches} must divide steps x episodes per update = "
                         f"{length} x {episodes} = {length * episodes}")
    learning = Learner(cfg, apply, dist, optimizer, env.discount, length, episodes, policy.head_penalty,
                       bc=None if bc is None else bc(apply, dist), shard=shard_lanes)

    def init(key, family: TaskFamily) -> TrainState:
        key_params, key_train = jax.random.split(key)
        obs = jnp.zeros((env.obs_dim,), jnp.float32)
        params = init_net(key_params, obs, jnp.zeros((), jnp.int32), family.descriptor[0])
        stats = lambda shape: obs_stats().init_state(jax.ShapeDtypeStruct(shape, jnp.float32))
        aux = PPOAux(obs=stats((env.obs_dim,)) if cfg.normalize_obs else None,
                     value=MovingStats.create(family.n_tasks) if cfg.normalize_value else None)
        rollout = collector.fresh(family, jax.random.fold_in(key, 1)) if cfg.unroll_length else None
        return TrainState(params=params, opt_state=optimizer.init(params), key=key_train,
                          step=jnp.zeros((), jnp.int32), aux=aux, rollout=rollout)

    def update(state: TrainState, family: TaskFamily):
        keys = split_keys(state)
        collected = collector.collect(state.params, state.aux, family, keys[1], state.rollout)
        return learning.learn(state, family, collected, keys)

    def act(state: TrainState, obs, task_id, descriptor):
        out, _ = apply(state.params, collector.normalize(state.aux, obs), task_id, descriptor)
        return dist.mode(out, state.params.get("log_std"))

    return Trainer(init=init, update=update, act=act, parts=PPOParts(collector, learning))

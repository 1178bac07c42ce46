"""Training by differentiable rollouts: loss = -mean discounted return, backpropagated through
the dynamics (`lax.scan` over time), optax Adam behind a global-norm clip.

`make_diffrollout` returns a `Trainer` for ONE parameter set and a task distribution; the
specialists are `jax.vmap` of the same functions over one-task families (`population.py`).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from gensp_jax.policies.networks import head_penalty
from gensp_jax.errors import bounded
from gensp_jax.sharding import no_sharding
from gensp_jax.tasks.base import Env, TaskFamily
from gensp_jax.train.base import Trainer, TrainState, init_policy_params, make_optimizer, nonfinite_flag, per_task_mean
from gensp_jax.train.rollout import family_returns, lane_tasks

SCHEDULES = ("constant", "cosine")
SAMPLINGS = ("stratified", "random")


@dataclasses.dataclass(frozen=True)
class DiffRolloutConfig:
    """Validated `trainer` group for `name: diffrollout`. `updates` and the episode counts set
    shapes and loop lengths (static); the rest are plain numbers."""

    updates: int = bounded(1000, ge=1)
    lr: float = bounded(1e-2, gt=0)
    lr_schedule: str = "cosine"
    lr_final_fraction: float = bounded(0.01, ge=0, le=1)
    max_grad_norm: float = bounded(1.0, gt=0)
    task_sampling: str = "stratified"
    max_consecutive_nonfinite: int = bounded(10, ge=0)
    remat: bool = False
    unroll: int = bounded(1, ge=1)
    window: int = bounded(0, ge=0)  # 0: full backpropagation


def make_diffrollout(cfg: DiffRolloutConfig, env: Env, net: nn.Module, episodes: int,
                     penalty_weight: float = 0.0, shard_lanes=no_sharding) -> Trainer:
    """Trainer whose update rolls out `episodes` lanes of the family and takes one Adam step.

    shard_lanes: `sharding.LaneSharding` placing the lane batch on a device mesh (default: none).

    Metrics per update: loss, mean_return (batch mean of the discounted return), task_return
    (`[N]`: its mean per task), grad_norm
    (before clipping), param_norm, nonfinite (1.0 if this update was skipped for non-finite
    gradients). `cfg.window` > 0 truncates backpropagation to windows of that many steps.
    """
    optimizer = make_optimizer(cfg.lr, cfg.lr_schedule, cfg.lr_final_fraction, cfg.updates,
                               cfg.max_grad_norm, cfg.max_consecutive_nonfinite)

    def loss_fn(params, family: TaskFamily, key):
        key_tasks, key_lanes = jax.random.split(key)
        tasks = shard_lanes(lane_tasks(key_tasks, family, episodes, cfg.task_sampling, env))
        act = lambda obs, tid, desc, t: net.apply(params, obs, tid, desc)
        returns = family_returns(env, act, family, tasks, shard_lanes(jax.random.split(key_lanes, episodes)),
                                 cfg.remat, cfg.unroll, cfg.window)
        mean_return = jnp.mean(returns)
        return -mean_return + penalty_weight * head_penalty(params), (mean_return,
                                                                      per_task_mean(returns, tasks, family.n_tasks))

    def init(key, family: TaskFamily) -> TrainState:
        key_params, key_train = jax.random.split(key)
        params = init_policy_params(net, key_params, env, family)
        return TrainState(params=params, opt_state=optimizer.init(params), key=key_train,
                          step=jnp.zeros((), jnp.int32))

    def update(state: TrainState, family: TaskFamily):
        key, key_loss = jax.random.split(state.key)
        (loss, (mean_return, task_return)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, family, key_loss)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, "mean_return": mean_return, "task_return": task_return,
                   "grad_norm": optax.tree.norm(grads),
                   "param_norm": optax.tree.norm(params), "nonfinite": nonfinite_flag(opt_state)}
        return state.replace(params=params, opt_state=opt_state, key=key, step=state.step + 1), metrics

    def act(state: TrainState, obs, task_id, descriptor):
        return net.apply(state.params, obs, task_id, descriptor)

    return Trainer(init=init, update=update, act=act)

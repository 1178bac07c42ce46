"""PPO's learning from a rollout: `Learner.learn` turns a `Rollout` into GAE advantages and
value targets (`prepare`), then runs `epochs` x `minibatches` clipped-surrogate steps
(`lax.scan` over both) and the next state (`finish`). Its pieces let
`population.learn_together` run two populations' minibatch steps in one loop."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from gensp_jax.policies.networks import head_penalty
from gensp_jax.sharding import no_sharding
from gensp_jax.tasks.base import TaskFamily
from gensp_jax.train.base import TrainState, nonfinite_flag, per_task_mean
from gensp_jax.train.ppo.collect import Rollout, lane_act_mask
from gensp_jax.train.ppo.config import PPOConfig
from gensp_jax.train.ppo.losses import compute_gae, normalize_advantages, ppo_loss
from gensp_jax.train.ppo.networks import obs_stats


def split_keys(state: TrainState):
    """An update's keys `[4, 2]`: the next state's, the rollout's, the minibatch order's, BC's."""
    return jax.random.split(state.key, 4)


@struct.dataclass
class LearnInputs:
    """An update's learning inputs (`Learner.prepare`): the flat samples `data` `{name: [S,
    ...]}` (S = steps x lanes), the statistics `aux` with this batch's value targets, the RL
    loss weight `alpha` `[]` (BC+RL's schedule, else 1), the epochs' keys `[epochs, 2]` and the
    rollout's mean return per task `task_return` `[N]` (segments: each lane's last finished
    episode counted for the lane's task of this segment, exact under stratified task sampling,
    where a lane keeps its task)."""

    data: dict
    aux: Any
    alpha: jax.Array
    epoch_keys: jax.Array
    task_return: jax.Array


@dataclasses.dataclass(frozen=True)
class Learner:
    """A PPO trainer's learning on rollouts of `length` steps x `episodes` lanes: `prepare(state,
    family, collected, keys) -> LearnInputs`; per epoch `epoch_batches(inputs, key_epoch) ->
    (batches [M, S / M, ...], keys [M, 2])`; per minibatch `minibatch((params, opt_state), batch,
    key, family, alpha) -> ((params, opt_state), stats)`, a step of `optimizer` on `loss` (whose
    head penalty is weighed by `head_penalty_coef`);
    `finish(state, collected, inputs, keys, params, opt_state, stats [E, M]) -> (state, metrics)`.
    `bc`: the BC+RL term (`bc.BCTerm`) or None; `shard`: `sharding.LaneSharding` of each
    minibatch's samples."""

    cfg: PPOConfig
    apply: Callable
    dist: Any
    optimizer: optax.GradientTransformation
    discount: float
    length: int
    episodes: int
    head_penalty_coef: float = 0.0
    bc: Any = None
    shard: Any = no_sharding

    @property
    def n_samples(self) -> int:
        return self.length * self.episodes

    def learn(self, state: TrainState, family: TaskFamily, collected: Rollout, keys):
        """The update after the rollout: `collected` = `Collector.collect`'s, `keys` =
        `split_keys(state)`; `epochs` x `minibatches` steps (`lax.scan` over both)."""
        inputs = self.prepare(state, family, collected, keys)

        def epoch(carry, key_epoch):
            batches, keys_mb = self.epoch_batches(inputs, key_epoch)
            step = lambda c, x: self.minibatch(c, x[0], x[1], family, inputs.alpha)
            return jax.lax.scan(step, carry, (batches, keys_mb))

        (params, opt_state), stats = jax.lax.scan(epoch, (state.params, state.opt_state), inputs.epoch_keys)
        return self.finish(state, collected, inputs, keys, params, opt_state, stats)

    def loss(self, params, batch, family: TaskFamily, alpha, key):
        """The minibatch loss: alpha x `ppo_loss` + the head penalty (+ BC+RL's term)."""
        rl, stats = ppo_loss(self.dist, self.apply, params, batch, self.cfg)
        loss = alpha * rl + self.head_penalty_coef * head_penalty(params["actor"])
        if self.bc is not None:
            bc_loss = self.bc.loss(params, family, key)
            stats = {**stats, "bc_loss": bc_loss}
            loss = loss + bc_loss
        return loss, stats

    def prepare(self, state: TrainState, family: TaskFamily, collected: Rollout, keys) -> LearnInputs:
        """The learning's inputs from a rollout: advantages, value targets and the flat samples."""
        cfg, length, episodes = self.cfg, self.length, self.episodes
        traj, tasks = collected.traj, collected.tasks
        adv, target = compute_gae(traj.reward * cfg.reward_scale, traj.value, traj.done, collected.last_value,
                                  self.discount, cfg.gae_lambda)
        adv = normalize_advantages(adv, tasks, family.n_tasks, cfg.advantage_norm, traj.valid)
        flat = lambda x: x.reshape((self.n_samples,) + x.shape[2:])
        per_lane = lambda x: flat(jnp.broadcast_to(x[None], (length,) + x.shape))
        aux = state.aux
        if aux.value is not None:  # targets in the critic's units, statistics including this batch
            aux = aux.replace(value=aux.value.update(flat(target), per_lane(tasks), cfg.value_stats_decay,
                                                     flat(traj.valid)))
        critic_target = flat(target) if aux.value is None else aux.value.normalize(flat(target), per_lane(tasks))
        data = {"obs": flat(traj.obs), "action": flat(traj.action), "log_prob": flat(traj.log_prob),
                "advantage": flat(adv), "target": critic_target,
                "task_id": per_lane(family.task_ids[tasks]), "descriptor": per_lane(family.descriptor[tasks]),
                "time": flat(jnp.broadcast_to(collected.times.reshape(length, -1), (length, episodes))),
                "valid": flat(traj.valid)}
        act_mask = lane_act_mask(family, tasks)
        if act_mask is not None:
            data["act_mask"] = per_lane(act_mask)
        alpha = jnp.ones(()) if self.bc is None else self.bc.alpha(state.step)
        return LearnInputs(data=data, aux=aux, alpha=alpha, epoch_keys=jax.random.split(keys[2], cfg.epochs),
                           task_return=per_task_mean(collected.returns, tasks, family.n_tasks))

    def epoch_batches(self, inputs: LearnInputs, key_epoch):
        """One epoch's minibatches `[minibatches, samples / minibatches, ...]` and their keys."""
        key_order, key_mb = jax.random.split(key_epoch)
        order = jax.random.permutation(key_order, self.n_samples).reshape(self.cfg.minibatches, -1)
        batches = self.shard(jax.tree.map(lambda x: x[order], inputs.data), axis=1)
        return batches, jax.random.split(key_mb, self.cfg.minibatches)

    def minibatch(self, carry, batch, key, family: TaskFamily, alpha):
        """One clipped-surrogate step: `carry` = (params, opt_state)."""
        params, opt_state = carry
        (loss, stats), grads = jax.value_and_grad(self.loss, has_aux=True)(params, batch, family, alpha, key)
        updates, opt_state = self.optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        stats = {**stats, "loss": loss, "grad_norm": optax.tree.norm(grads), "nonfinite": nonfinite_flag(opt_state)}
        return (params, opt_state), stats

    def finish(self, state: TrainState, collected: Rollout, inputs: LearnInputs, keys, params, opt_state, stats):
        """The next state and the update's metrics after the minibatch steps (`stats` `[E, M]`)."""
        aux = inputs.aux
        if aux.obs is not None:  # after the update, so the batch's log-probs stayed consistent
            aux = aux.replace(obs=obs_stats().update(aux.obs, collected.traj.raw_obs, std_min_value=1e-3))
        metrics = {k: v.mean() for k, v in stats.items() if k != "nonfinite"}
        # Segments: the lanes that finished an episode (NaN before any has).
        mean_return = collected.returns.mean() if collected.carry is None else jnp.nanmean(collected.returns)
        metrics.update(mean_return=mean_return, task_return=inputs.task_return, nonfinite=stats["nonfinite"].sum())
        new = state.replace(params=params, opt_state=opt_state, key=keys[0], step=state.step + 1, aux=aux,
                            rollout=collected.carry)
        return new, metrics

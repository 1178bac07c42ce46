"""PPO inside jit, for one parameter set and a task distribution (specialists: vmap it).

One update = collect `episodes` full episodes (`lax.scan` over time, lanes drawing tasks like
the differentiable-rollout trainer), or with `unroll_length` the next steps of episodes carried
between updates (bootstrapped from the critic), the actor alone at each step and a separate
critic once on all the steps' observations after the last -> `compute_gae` -> `epochs` passes of
`minibatches` clipped-surrogate steps (`lax.scan` over both). Small pure pieces: `collect`,
`compute_gae`, `normalize_advantages`, `ppo_loss`. Optional behavior-cloning term for BC+RL: see `bc.py`.
`collect_together` plays a generalist's and its specialists' lanes in one rollout, one env step
for both per time step, their env states one batch through the loop (`make_population` uses it
through `Trainer.parts`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from gensp_jax.policies.distributions import Categorical, Gaussian
from gensp_jax.errors import ConfigError, bounded
from gensp_jax.policies.networks import PolicyConfig, crop_to, fits_into, head_penalty, pad_into
from gensp_jax.sharding import is_unsharded, no_sharding
from gensp_jax.tasks.base import Env, TaskFamily
from gensp_jax.train.base import Trainer, TrainState, make_optimizer, nonfinite_flag
from gensp_jax.tasks.embodiment import concat_groups, group_key
from gensp_jax.train.rollout import LaneGroup, lane_groups, lane_tasks

LOG_STDS = ("state_independent", "state_dependent")
ADV_NORMS = ("batch", "per_task", "none")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Validated `trainer` group for `name: ppo`. `updates`, `unroll_length`, `epochs`,
    `minibatches` and the episode counts are static (loop lengths, shapes); the rest are plain
    numbers.

    unroll_length: steps each lane plays per update. 0: whole episodes from reset (nothing to
    bootstrap). Else a divisor of the horizon: the lanes' episodes carry over from update to
    update (`TrainState.rollout`), each update plays their next `unroll_length` steps and
    bootstraps the advantages from the critic's value of the state reached (as brax's PPO
    does), so one episode's samples feed horizon / unroll_length updates."""

    updates: int = bounded(200, ge=1)
    unroll_length: int = bounded(0, ge=0)  # 0: whole episodes
    epochs: int = bounded(4, ge=1)
    minibatches: int = bounded(4, ge=1)
    lr: float = bounded(3e-3, gt=0)
    lr_schedule: str = "cosine"
    lr_final_fraction: float = bounded(0.05, ge=0, le=1)
    max_grad_norm: float = bounded(0.5, gt=0)
    gae_lambda: float = bounded(0.95, ge=0, le=1)
    clip_eps: float = bounded(0.2, gt=0)
    vf_coef: float = bounded(0.5, ge=0)
    ent_coef: float = bounded(0.0, ge=0)
    log_std: str = "state_independent"
    init_log_std: float = bounded(-0.5, ge=-20, le=5)  # std from 2e-9 to 148
    tanh: bool = False
    action_scale: float = bounded(1.0, gt=0)
    share_encoder: bool = False
    normalize_obs: bool = False
    normalize_value: bool = True
    value_stats_decay: float = bounded(0.9, ge=0, lt=1)
    critic_time: bool = True
    reward_scale: float = bounded(1.0, gt=0)
    advantage_norm: str = "per_task"
    task_sampling: str = "stratified"
    max_consecutive_nonfinite: int = bounded(10, ge=0)


@struct.dataclass
class MovingStats:
    """Per-task exponential moving mean / variance `[N]` of the value targets, so tasks with
    different return scales each get a well-resolved critic. Cumulative statistics (brax's
    running_statistics) stay dominated by the huge returns of the first, diverging policies;
    these follow the current policy's returns."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, n_tasks: int):
        return cls(mean=jnp.zeros((n_tasks,)), var=jnp.ones((n_tasks,)), count=jnp.zeros(()))

    def update(self, x, task, decay: float, weight=None):
        """Fold in targets `x [B]` of lanes playing `task [B]` (samples weighted by `weight [B]`,
        e.g. 0 after an episode terminated)."""
        onehot = jax.nn.one_hot(task, self.mean.shape[0])          # [B, N]
        if weight is not None:
            onehot = onehot * weight[:, None]
        n = onehot.sum(0)
        seen = n > 0
        mean = (x @ onehot) / jnp.maximum(n, 1.0)
        var = ((x**2) @ onehot) / jnp.maximum(n, 1.0) - mean**2
        d = jnp.where((self.count > 0) & seen, decay, jnp.where(seen, 0.0, 1.0))
        return MovingStats(mean=d * self.mean + (1 - d) * mean,
                           var=d * self.var + (1 - d) * jnp.maximum(var, 0.0), count=self.count + 1)

    def normalize(self, x, task):
        return (x - self.mean[task]) / jnp.sqrt(self.var[task] + 1e-8)

    def denormalize(self, x, task):
        return x * jnp.sqrt(self.var[task] + 1e-8) + self.mean[task]


@struct.dataclass
class PPOAux:
    """Observation statistics (brax's `RunningStatisticsState`) and value-target statistics
    (`MovingStats`); None where that normalization is off."""

    obs: Any = None
    value: Any = None


@struct.dataclass
class Transition:
    """One collected step, stacked `[T, L, ...]` by `collect` (task fields `[L]`)."""

    obs: jax.Array        # normalized, as the policy saw it
    raw_obs: jax.Array    # what the env emitted (the normalizer's statistics are of these)
    action: jax.Array     # pre-squash sample (Gaussian) or index (categorical)
    log_prob: jax.Array
    value: jax.Array      # the critic's, in return units (a separate critic's from `Collector.values`)
    reward: jax.Array
    done: jax.Array
    valid: jax.Array      # 1.0 while the episode had not terminated before this step


def distribution_for(env: Env, cfg: PPOConfig):
    """Categorical for envs with `n_actions`, else a (tanh-)Gaussian over `act_dim`. With a
    state-dependent std, `init_log_std` is added to the network's log-std output (which starts
    near 0), so both parametrizations start from the same std."""
    n_actions = getattr(env, "n_actions", None)
    if n_actions:
        return Categorical(n_actions)
    offset = cfg.init_log_std if cfg.log_std == "state_dependent" else 0.0
    return Gaussian(env.act_dim, tanh=cfg.tanh, scale=cfg.action_scale, log_std_offset=offset)


def compute_gae(rewards, values, dones, last_value, gamma: float, lam: float):
    """Generalized advantage estimates over time-major `[T, L]` arrays.

    delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t;  A_t = delta_t + gamma lam (1 - d_t) A_{t+1};
    V_T = `last_value [L]`. Returns (advantages `[T, L]`, value targets A + V `[T, L]`).
    """
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    not_done = 1.0 - dones.astype(values.dtype)
    deltas = rewards + gamma * not_done * next_values - values

    def backward(adv_next, x):
        delta, nd = x
        adv = delta + gamma * lam * nd * adv_next
        return adv, adv

    _, adv = jax.lax.scan(backward, jnp.zeros_like(last_value), (deltas, not_done), reverse=True)
    return adv, adv + values


def normalize_advantages(adv, lane_task, n_tasks: int, mode: str, valid=None):
    """`adv [T, L]` to zero mean, unit std over the batch, or over each task's lanes
    (`lane_task [L]`) so tasks with different return scales weigh alike; `none` keeps it.
    Statistics are over the samples where `valid [T, L]` is 1 (all of them if None)."""
    if mode == "none":
        return adv
    valid = jnp.ones_like(adv) if valid is None else valid
    if mode == "batch":
        mean = jnp.sum(adv * valid) / jnp.maximum(valid.sum(), 1.0)
        std = jnp.sqrt(jnp.sum(valid * (adv - mean) ** 2) / jnp.maximum(valid.sum(), 1.0))
        return (adv - mean) / (std + 1e-8)
    onehot = jax.nn.one_hot(lane_task, n_tasks)                 # [L, N]
    count = valid.sum(0) @ onehot                               # [N]
    mean = ((adv * valid).sum(0) @ onehot) / jnp.maximum(count, 1.0)       # [N]
    var = ((adv**2 * valid).sum(0) @ onehot) / jnp.maximum(count, 1.0) - mean**2
    std = jnp.sqrt(jnp.maximum(var, 0.0)) + 1e-8
    return (adv - (onehot @ mean)[None]) / (onehot @ std)[None]


def ppo_loss(dist, apply, params, batch, cfg: PPOConfig, count=None):
    """Clipped surrogate + value loss - entropy bonus on a minibatch dict of flat arrays:
    obs `[B, obs_dim]`, task_id, descriptor, action, log_prob, advantage, target `[B]` (the
    value target in the critic's units: normalized when `normalize_value`). Optional: `valid [B]`
    weights samples (0 after an episode terminated), `act_mask [B, act_dim]` keeps padded action
    dimensions out of the log-probabilities and the entropy. Means are over the valid samples;
    `count []` (default: their number) is the divisor in their place, so that the losses of a
    minibatch's shards add up to the minibatch's (`learn_together`)."""
    out, value = apply(params, batch["obs"], batch["task_id"], batch["descriptor"], batch.get("time"))
    log_std = params.get("log_std")
    act_mask = batch.get("act_mask")
    logp = dist.log_prob(out, batch["action"], log_std, act_mask)
    ratio = jnp.exp(logp - batch["log_prob"])
    adv = batch["advantage"]
    valid = batch.get("valid", jnp.ones_like(adv))
    count = jnp.sum(valid) if count is None else count
    mean = lambda x: jnp.sum(x * valid) / jnp.maximum(count, 1.0)
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv)
    policy_loss = -mean(surrogate)
    value_loss = 0.5 * mean((value - batch["target"]) ** 2)
    entropy = mean(dist.entropy(out, log_std, act_mask))
    loss = policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * entropy
    stats = {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
             "approx_kl": mean(batch["log_prob"] - logp),
             "clip_frac": mean((jnp.abs(ratio - 1.0) > cfg.clip_eps).astype(jnp.float32))}
    return loss, stats


def make_networks(policy: PolicyConfig, env: Env, n_tasks: int, specialist: bool, cfg: PPOConfig):
    """(init(key, obs, tid, desc) -> params, apply(params, obs, tid, desc, time=None, value=True,
    actor=True) -> (out, value), dist).

    Critic: a value head on the actor's encoder (`share_encoder`) or its own net of the same
    architecture and context (a multihead policy gets per-task value heads either way). With
    `critic_time`, the separate critic also reads the fraction of the episode elapsed `time`
    (`[...]` in [0, 1)): a finite-horizon value depends on the time to go, which the actor's
    observation does not show. A separate critic and the actor can be evaluated alone: `value=False`
    gives `(out, None)`, `actor=False` `(None, value)`, so that a rollout's steps run the actor and
    its critic runs once on all their observations (`Collector.values`); a shared encoder's value
    head comes with the actor's output either way."""
    dist = distribution_for(env, cfg)
    n_actions = getattr(env, "n_actions", None)
    width = n_actions or (2 * env.act_dim if cfg.log_std == "state_dependent" else env.act_dim)
    actor_net = policy.build(width, n_tasks, specialist, value_head=cfg.share_encoder, out_scale=0.01,
                         skip_dim=n_actions or env.act_dim)
    critic = None if cfg.share_encoder else policy.build(1, n_tasks, specialist, critic=True)
    learn_std = isinstance(dist, Gaussian) and cfg.log_std == "state_independent"
    timed = cfg.critic_time and critic is not None

    def critic_input(obs, time):
        if not timed:
            return obs
        time = jnp.zeros(obs.shape[:-1]) if time is None else jnp.broadcast_to(time, obs.shape[:-1])
        return jnp.concatenate([obs, time[..., None]], axis=-1)

    def init(key, obs, tid, desc):
        k_actor, k_critic = jax.random.split(key)
        params = {"actor": actor_net.init(k_actor, obs, tid, desc)}
        if critic is not None:
            params["critic"] = critic.init(k_critic, critic_input(obs, None), tid, desc)
        if learn_std:
            params["log_std"] = jnp.full((env.act_dim,), cfg.init_log_std, jnp.float32)
        return params

    def apply(params, obs, tid, desc, time=None, value=True, actor=True):
        if critic is None:
            return actor_net.apply(params["actor"], obs, tid, desc)
        out = actor_net.apply(params["actor"], obs, tid, desc) if actor else None
        v = critic.apply(params["critic"], critic_input(obs, time), tid, desc)[..., 0] if value else None
        return out, v

    return init, apply, dist


def _obs_stats():
    """brax's running statistics, imported on use (its import chain prints a line about an
    optional mujoco-warp backend; keep that out of our output)."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        from brax.training.acme import running_statistics
    return running_statistics


@struct.dataclass
class RolloutCarry:
    """Where the lanes' episodes stand between updates (PPO with `unroll_length`). `states`: the
    env states, one batch `[L_g, ...]` per embodiment group; per lane `[L]`: `tasks`, `alive`,
    `t` (the step of its episode the next segment starts at), `ret` (the discounted return so
    far), `last_return` (of its last finished episode, NaN before the first), `episodes` (how
    many it has finished)."""

    states: tuple
    tasks: jax.Array
    alive: jax.Array
    ret: jax.Array
    last_return: jax.Array
    t: jax.Array
    episodes: jax.Array


class Rollout(NamedTuple):
    """What `Collector.collect` gives the update. traj: Transition `[T, L]`; tasks: the lanes'
    task index `[L]`; returns `[L]`: the discounted return of the episode (whole episodes), or
    of each lane's last finished episode (segments; NaN until its first has finished);
    last_value `[L]`: the critic's value of the state after the last step, which GAE bootstraps
    from (0 where the episode ended); times `[T]` (whole episodes) or `[T, L]`: the fraction of
    the episode elapsed at each step; carry: the `RolloutCarry` for the next segment (None for
    whole episodes)."""

    traj: Transition
    tasks: jax.Array
    returns: jax.Array
    last_value: jax.Array
    times: jax.Array
    carry: Any = None


class Segment(NamedTuple):
    """Where a rollout starts: per embodiment group, its `Lanes` and env states; for all lanes,
    their tasks and alive flags `[L]`; the first step `t0` (`[]` for whole episodes, else per
    lane `[L]`); the keys of the steps and of the restart after an episode's last step."""

    lanes: tuple
    states: tuple
    tasks: jax.Array
    alive: jax.Array
    t0: jax.Array
    key_steps: jax.Array
    key_tasks: jax.Array
    key_reset: jax.Array


@dataclasses.dataclass(frozen=True)
class Collector:
    """Plays `episodes` lanes of a family with a stochastic policy (`collect`): whole episodes
    from their reset (`cfg.unroll_length` 0), or the next `cfg.unroll_length` steps of episodes
    carried from update to update (`RolloutCarry`), restarted after their last step."""

    env: Env
    apply: Any
    dist: Any
    episodes: int
    cfg: PPOConfig
    shard: Any = no_sharding  # sharding.LaneSharding of the lane batch

    @property
    def length(self) -> int:
        """Steps each lane plays per update."""
        return self.cfg.unroll_length or self.env.horizon

    def normalize(self, aux: PPOAux, obs):
        if aux.obs is None:
            return obs
        return _obs_stats().normalize(obs, aux.obs, max_abs_value=10.0)

    def value(self, aux: PPOAux, v, task):
        """The critic's output in return units (`task`: the lanes' task index)."""
        return v if aux.value is None else aux.value.denormalize(v, task)

    def collect(self, params, aux, family: TaskFamily, key, carry: RolloutCarry | None = None) -> Rollout:
        """`length` steps of every lane, from reset (`carry` None) or from `carry`. Each embodiment
        group's lanes are played as their own vmapped batch (`rollout.lane_groups`)."""
        groups = lane_groups(self.env, family, self.episodes)
        seg = self.open(groups, family, key, carry)
        shard = self.group_shard(groups)
        played = [self.play(g, len(groups), shard, params, aux, lanes, state, of_group(seg.alive, g),
                            of_group(seg.t0, g), seg.key_steps) for g, lanes, state in zip(groups, seg.lanes, seg.states)]
        rollout = self.close(groups, params, aux, family, seg, played, carry)
        return self.next_segment(rollout, lambda r: self.restart_ended(groups, family, seg, r))

    def group_shard(self, groups):
        return self.shard if len(groups) == 1 else no_sharding  # a group's lanes need not divide the mesh

    def open(self, groups, family: TaskFamily, key, carry: RolloutCarry | None) -> Segment:
        """The segment's start: fresh episodes drawn from `key` (`carry` None), else `carry`'s."""
        if (carry is None) != (self.cfg.unroll_length == 0):
            raise ConfigError("trainer.unroll_length", f"{self.cfg.unroll_length} plays segments of episodes carried "
                             f"between updates (the TrainState's rollout); 0 plays whole episodes, without")
        key_tasks, key_reset, key_steps = jax.random.split(key, 3)
        if carry is None:
            tasks = self.shard(lane_tasks(key_tasks, family, self.episodes, self.cfg.task_sampling, self.env))
            lanes = tuple(self.lanes(g, family, tasks) for g in groups)
            states = self.reset(groups, lanes, key_reset)
            alive, t0 = jnp.ones(tasks.shape), jnp.zeros((), jnp.int32)
        else:
            tasks, states, alive, t0 = carry.tasks, carry.states, carry.alive, carry.t
            lanes = tuple(self.lanes(g, family, tasks) for g in groups)
        return Segment(lanes, states, tasks, alive, t0, key_steps, key_tasks, key_reset)

    def fresh(self, family: TaskFamily, key) -> RolloutCarry:
        """A carry of new episodes at their step 0 (`init` of PPO with `unroll_length`)."""
        groups = lane_groups(self.env, family, self.episodes)
        unseen = jnp.full((self.episodes,), jnp.nan)
        return self.restart(groups, family, *jax.random.split(key), unseen, jnp.zeros((self.episodes,), jnp.int32))

    def restart(self, groups, family: TaskFamily, key_tasks, key_reset, last_return, episodes) -> RolloutCarry:
        """New episodes for every lane (tasks drawn, envs reset) after `episodes [L]` finished
        ones, the last with returns `last_return [L]`."""
        tasks = self.shard(lane_tasks(key_tasks, family, self.episodes, self.cfg.task_sampling, self.env))
        lanes = tuple(self.lanes(g, family, tasks) for g in groups)
        return RolloutCarry(states=self.reset(groups, lanes, key_reset), tasks=tasks, alive=jnp.ones(tasks.shape),
                            ret=jnp.zeros(tasks.shape), last_return=last_return,
                            t=jnp.zeros(tasks.shape, jnp.int32), episodes=episodes)

    def ended(self, carry: RolloutCarry):
        """The lanes whose episode reached the horizon or terminated (`[L]`, or `[N, L]` for a
        vmapped population's carry): they restart before the next segment."""
        return (carry.t >= self.env.horizon) | (carry.alive == 0)

    def restart_ended(self, groups, family: TaskFamily, seg: Segment, rollout: Rollout) -> Rollout:
        """`rollout` (segments, from `seg`) with its carry's `ended` lanes on new episodes (new
        tasks, reset envs), the others as they were, and the returns of the episodes they finished."""
        carry, ended = rollout.carry, self.ended(rollout.carry)
        new = self.restart(groups, family, seg.key_tasks, seg.key_reset, carry.ret, carry.episodes + 1)
        pick = lambda mask: lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)
        states = tuple(jax.tree.map(pick(of_group(ended, g)), s_new, s_old)
                       for g, s_new, s_old in zip(groups, new.states, carry.states))
        rest = jax.tree.map(pick(ended), new.replace(states=()), carry.replace(states=()))
        carry = rest.replace(states=states)
        return rollout._replace(returns=carry.last_return, carry=carry)

    def next_segment(self, rollout: Rollout, restart_ended) -> Rollout:
        """`rollout` ready for the next segment: `restart_ended(rollout)` behind one `cond` on
        whether any lane `ended` (whole episodes: as it is). A population's N vmapped rollouts
        pass all N here with a vmapped `restart_ended` (`collect_together`): a cond inside the
        vmap would become a select, restarting their lanes at every update."""
        if rollout.carry is None:
            return rollout
        return jax.lax.cond(jnp.any(self.ended(rollout.carry)), restart_ended, lambda r: r, rollout)

    def lanes(self, g: LaneGroup, family: TaskFamily, all_tasks) -> "Lanes":
        """What the lanes of group `g` play, given every lane's task `all_tasks [L]`."""
        tasks = all_tasks[g.lane_start:g.lane_stop]
        return Lanes(lane=jax.tree.map(lambda p: jnp.asarray(p)[tasks], family.params), tasks=tasks,
                     tid=family.task_ids[tasks], desc=family.descriptor[tasks], act_mask=lane_act_mask(family, tasks))

    def reset(self, groups, lanes, key_reset) -> tuple:
        """Each group's reset env states. Reset keys are the whole batch's, sliced, so one group
        draws what it always drew."""
        keys = jax.random.split(key_reset, self.episodes)
        shard = self.group_shard(groups)
        return tuple(jax.vmap(g.env.reset)(shard(keys[g.lane_start:g.lane_stop]), l.lane)
                     for g, l in zip(groups, lanes))

    def play(self, g: LaneGroup, n_groups: int, shard, params, aux, lanes: "Lanes", state, alive, t0, key_steps):
        """`length` steps of group `g`'s lanes (of `n_groups`) from env `state` at step `t0`:
        -> (Transition `[T, L_g]`, discounted rewards `[T, L_g]`, end state, end alive `[L_g]`)."""
        env = g.env

        def step(carry, inputs):
            (state, lanes_carry), (key_t, t) = carry, inputs
            raw_obs = jax.vmap(env.observe)(lanes.lane, state)
            act = self.decide(g, n_groups, shard, params, aux, lanes, raw_obs, key_t, t)
            state, reward, done = jax.vmap(env.step)(act.env_keys, lanes.lane, state, self.dist.postprocess(act.u))
            lanes_carry, out = self.advance(lanes_carry, act, reward, done, env.discount)
            return (state, lanes_carry), out

        (state, (_, alive)), (traj, disc) = jax.lax.scan(step, (state, self.start_carry(alive, t0)),
                                                          self.step_inputs(key_steps, t0))
        return traj, disc, state, alive

    def close(self, groups, params, aux, family: TaskFamily, seg: Segment, played, carry) -> Rollout:
        """The `Rollout` of the groups' `played` (`play`'s outputs) from `seg`. Segments
        bootstrap from the critic's value of their end state, and their carry holds the end
        states; `next_segment` restarts the episodes that ended."""
        traj = concat_groups([p[0] for p in played], axis=1)
        returns = concat_groups([p[1] for p in played], axis=1).sum(0)
        horizon = self.env.horizon
        times = self.step_times(seg.t0) / horizon
        if traj.value is None:
            traj = traj.replace(value=self.values(params, aux, family, seg.tasks, traj.obs, times))
        if carry is None:  # The episode ends at the horizon: the last step is terminal.
            return Rollout(traj.replace(done=traj.done.at[-1].set(True)), seg.tasks, returns,
                           jnp.zeros(seg.tasks.shape), times)
        t_end = seg.t0 + self.length
        alive = concat_groups([p[3] for p in played])
        new = carry.replace(states=tuple(p[2] for p in played), alive=alive, ret=carry.ret + returns, t=t_end)
        value = concat_groups([self.state_value(g, params, aux, lanes, p[2], of_group(t_end, g))
                               for g, lanes, p in zip(groups, seg.lanes, played)])
        last_value = jnp.where(self.ended(new), 0.0, value)  # nothing bootstrapped where the episode ended
        done = traj.done[-1]
        traj = traj.replace(done=traj.done.at[-1].set(jnp.where(t_end >= horizon, jnp.ones_like(done), done)))
        return Rollout(traj, seg.tasks, new.last_return, last_value, times, new)

    def values(self, params, aux, family: TaskFamily, tasks, obs, times):
        """The critic's values `[T, L]` (return units) of a rollout's normalized observations `obs
        [T, L, obs_dim]` at the episode fractions `times` (`[T]` or `[T, L]`), the lanes playing
        `tasks [L]`: one batched evaluation after the last step, where a separate critic's
        evaluation at each step would be a set of kernels per step inside the rollout's loop."""
        tid, desc = family.task_ids[tasks], family.descriptor[tasks]
        return jax.vmap(lambda o, time: self.value_of(params, aux, o, tid, desc, time, tasks))(obs, times)

    def state_value(self, g: LaneGroup, params, aux, lanes: "Lanes", state, t):
        """The critic's value `[L_g]` (return units) of group `g`'s env `state` at step `t`."""
        obs = self.normalize(aux, jax.vmap(g.env.observe)(lanes.lane, state))
        return self.value_of(params, aux, obs, lanes.tid, lanes.desc, t / g.env.horizon, lanes.tasks)

    def value_of(self, params, aux, obs, tid, desc, time, tasks):
        """The critic's value `[L]` (return units) of `[L]` lanes' normalized observations `obs`
        at the episode fraction `time`, the lanes playing `tasks` (the actor is not evaluated
        unless it shares the critic's encoder)."""
        return self.value(aux, self.apply(params, obs, tid, desc, time, actor=False)[1], tasks)

    # The pieces of one step, so that `collect_together` can play two populations' lanes with one
    # env.step per time step.

    def step_inputs(self, key_steps, t0):
        """The scan's inputs: a key and the episode's step (`step_times`) for each step."""
        return jax.random.split(key_steps, self.length), self.step_times(t0)

    def step_times(self, t0):
        """`[T]` or `[T, L]`: the episode's step at each of the `length` steps from `t0` (`[]` or `[L]`)."""
        return t0 + jnp.arange(self.length).reshape((self.length,) + (1,) * jnp.ndim(t0))

    def start_carry(self, alive, t0):
        """The lanes' part of the rollout's carry besides their env states: (the discount at step
        `t0`, `alive`)."""
        return jnp.asarray(self.env.discount, jnp.float32) ** t0, alive

    def decide(self, g: LaneGroup, n_groups: int, shard, params, aux, lanes: "Lanes", raw_obs, key_t, t) -> "Action":
        """The policy's sample for the lanes' observations `raw_obs` (as the env emitted them) at
        step `t`, and the env's step keys."""
        k_act, k_env = jax.random.split(key_t)
        obs = self.normalize(aux, raw_obs)
        out, value = self.apply(params, obs, lanes.tid, lanes.desc, t / g.env.horizon, value=False)
        value = None if value is None else self.value(aux, value, lanes.tasks)  # None: `close` evaluates it
        log_std = params.get("log_std")
        u = self.dist.sample(group_key(k_act, g.index, n_groups), out, log_std)
        if lanes.act_mask is not None:  # padded dims: a fixed 0, out of the physics and the loss
            u = u * lanes.act_mask
        logp = self.dist.log_prob(out, u, log_std, lanes.act_mask)
        env_keys = shard(jax.random.split(k_env, self.episodes)[g.lane_start:g.lane_stop])
        return Action(u=u, raw_obs=raw_obs, obs=obs, log_prob=logp, value=value, env_keys=env_keys)

    @staticmethod
    def advance(carry, act: "Action", reward, done, discount: float):
        """-> (next `start_carry`, (Transition, discounted reward)) after the env stepped with `act`."""
        disc, alive = carry
        reward = reward * alive  # an env may keep paying after its terminal step; we do not
        tr = Transition(obs=act.obs, raw_obs=act.raw_obs, action=act.u, log_prob=act.log_prob, value=act.value,
                        reward=reward, done=done, valid=alive)
        return (disc * discount, alive * (1.0 - done)), (tr, disc * reward)


@struct.dataclass
class Lanes:
    """What a batch of lanes plays: task params, task index, ids and descriptors `[L, ...]`,
    action mask `[L, act_dim]` or None."""

    lane: Any
    tasks: jax.Array
    tid: jax.Array
    desc: jax.Array
    act_mask: Any = None


@struct.dataclass
class Action:
    """One step's policy output for `[L]` lanes, and the keys the env steps them with."""

    u: jax.Array
    raw_obs: jax.Array
    obs: jax.Array
    log_prob: jax.Array
    value: jax.Array | None  # None: a separate critic, evaluated after the rollout (`Collector.values`)
    env_keys: jax.Array


def of_group(x, g: LaneGroup):
    """Group `g`'s lanes of a per-lane array `x [L, ...]`; a scalar as it is."""
    return x if jnp.ndim(x) == 0 else x[g.lane_start:g.lane_stop]


def lane_act_mask(family: TaskFamily, tasks):
    """`[L, act_dim]` action mask of lanes playing `tasks [L]`, or None (one embodiment)."""
    mask = family.act_mask
    return None if mask is None else jnp.asarray(mask, jnp.float32)[tasks]


def make_ppo(cfg: PPOConfig, env: Env, policy: PolicyConfig, n_tasks: int, episodes: int,
             specialist: bool = False, bc=None, shard_lanes=no_sharding,
             optimizer: optax.GradientTransformation | None = None, stack: bool = False) -> Trainer:
    """PPO `Trainer` over `episodes` lanes per update. `bc(apply, dist) -> bc.BCTerm` adds the
    behavior-cloning loss for BC+RL. Each of the `episodes` lanes plays `cfg.unroll_length`
    steps per update (0: a whole episode). Metrics per update: loss, mean_return (the mean of
    `Rollout.returns`), value_loss, entropy, approx_kl, clip_frac, grad_norm, nonfinite (skipped
    optimizer steps).
    shard_lanes: `sharding.LaneSharding` placing the lanes and each minibatch's samples on a
    device mesh (default: none).
    optimizer: an optax transformation in place of `make_optimizer`'s from `cfg`; its state is
    an `optax.ApplyIfFiniteState` (`skip_nonfinite(...)` or `optax.apply_if_finite(...)`), which
    the `nonfinite` metric reads.
    stack: whether a population of this generalist steps both populations' minibatches as one
    batch (`Learning.stack`)."""
    init_net, apply, dist = make_networks(policy, env, n_tasks, specialist, cfg)
    bc = None if bc is None else bc(apply, dist)
    steps_per_update = cfg.epochs * cfg.minibatches
    default_optimizer = optimizer is None
    if default_optimizer:
        optimizer = make_optimizer(cfg.lr, cfg.lr_schedule, cfg.lr_final_fraction, cfg.updates * steps_per_update,
                                   cfg.max_grad_norm, cfg.max_consecutive_nonfinite)
    if cfg.unroll_length < 0 or (cfg.unroll_length and env.horizon % cfg.unroll_length):
        raise ConfigError("trainer.unroll_length", f"{cfg.unroll_length} must be 0 (whole episodes) or divide "
                         f"the horizon {env.horizon}")
    collector = Collector(env, apply, dist, episodes, cfg, shard_lanes)
    length = collector.length
    n_samples = length * episodes
    if n_samples % cfg.minibatches:
        raise ConfigError("trainer.minibatches", f"{cfg.minibatches} must divide steps x episodes per update = "
                         f"{length} x {episodes} = {n_samples}")

    def init(key, family: TaskFamily) -> TrainState:
        key_params, key_train = jax.random.split(key)
        obs = jnp.zeros((env.obs_dim,), jnp.float32)
        params = init_net(key_params, obs, jnp.zeros((), jnp.int32), family.descriptor[0])
        stats = lambda shape: _obs_stats().init_state(jax.ShapeDtypeStruct(shape, jnp.float32))
        aux = PPOAux(obs=stats((env.obs_dim,)) if cfg.normalize_obs else None,
                     value=MovingStats.create(family.n_tasks) if cfg.normalize_value else None)
        rollout = collector.fresh(family, jax.random.fold_in(key, 1)) if cfg.unroll_length else None
        return TrainState(params=params, opt_state=optimizer.init(params), key=key_train,
                          step=jnp.zeros((), jnp.int32), aux=aux, rollout=rollout)

    def minibatch_loss(params, batch, family, alpha, key, count=None, penalty_scale=1.0):
        rl, stats = ppo_loss(dist, apply, params, batch, cfg, count)
        loss = alpha * rl + penalty_scale * policy.head_penalty * head_penalty(params["actor"])
        if bc is not None:
            bc_loss = bc.loss(params, family, key)
            stats = {**stats, "bc_loss": bc_loss}
            loss = loss + bc_loss
        return loss, stats

    def prepare(state: TrainState, family: TaskFamily, collected: Rollout, keys) -> "LearnInputs":
        """The learning's inputs from a rollout: advantages, value targets and the flat samples."""
        traj, tasks = collected.traj, collected.tasks
        adv, target = compute_gae(traj.reward * cfg.reward_scale, traj.value, traj.done, collected.last_value,
                                  env.discount, cfg.gae_lambda)
        adv = normalize_advantages(adv, tasks, family.n_tasks, cfg.advantage_norm, traj.valid)
        flat = lambda x: x.reshape((n_samples,) + x.shape[2:])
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
        alpha = jnp.ones(()) if bc is None else bc.alpha(state.step)
        return LearnInputs(data=data, aux=aux, alpha=alpha, epoch_keys=jax.random.split(keys[2], cfg.epochs))

    def epoch_batches(inputs: "LearnInputs", key_epoch):
        """One epoch's minibatches `[minibatches, samples / minibatches, ...]` and their keys."""
        key_order, key_mb = jax.random.split(key_epoch)
        order = jax.random.permutation(key_order, n_samples).reshape(cfg.minibatches, -1)
        batches = shard_lanes(jax.tree.map(lambda x: x[order], inputs.data), axis=1)
        return batches, jax.random.split(key_mb, cfg.minibatches)

    def minibatch(carry, batch, key, family: TaskFamily, alpha):
        """One clipped-surrogate step: `carry` = (params, opt_state)."""
        params, opt_state = carry
        (loss, stats), grads = jax.value_and_grad(minibatch_loss, has_aux=True)(params, batch, family, alpha, key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        stats = {**stats, "loss": loss, "grad_norm": optax.tree.norm(grads), "nonfinite": nonfinite_flag(opt_state)}
        return (params, opt_state), stats

    def finish(state: TrainState, collected: Rollout, inputs: "LearnInputs", keys, params, opt_state, stats):
        """The next state and the update's metrics after the minibatch steps (`stats` `[E, M]`)."""
        aux = inputs.aux
        if aux.obs is not None:  # after the update, so the batch's log-probs stayed consistent
            aux = aux.replace(obs=_obs_stats().update(aux.obs, collected.traj.raw_obs, std_min_value=1e-3))
        metrics = {k: v.mean() for k, v in stats.items() if k != "nonfinite"}
        # Segments: the lanes that finished an episode (NaN before any has).
        mean_return = collected.returns.mean() if collected.carry is None else jnp.nanmean(collected.returns)
        metrics.update(mean_return=mean_return, nonfinite=stats["nonfinite"].sum())
        new = state.replace(params=params, opt_state=opt_state, key=keys[0], step=state.step + 1, aux=aux,
                            rollout=collected.carry)
        return new, metrics

    # Trainers with equal `stack_key`s can step their populations as one stacked batch (`learn_together`):
    # only on the default optimizer, whose state mirrors the params' tree (so it pads as they do).
    stackable = default_optimizer and bc is None and policy.embeds_specialist()
    stack_key = (cfg, policy, env.obs_dim, env.act_dim) if stackable else None
    learning = Learning(cfg.epochs, cfg.minibatches, prepare, epoch_batches, minibatch, finish,
                        loss=minibatch_loss, optimizer=optimizer,
                        stack_key=stack_key, stack=stack)

    def update(state: TrainState, family: TaskFamily):
        keys = split_keys(state)
        collected = collector.collect(state.params, state.aux, family, keys[1], state.rollout)
        return learning.learn(state, family, collected, keys)

    def act(state: TrainState, obs, task_id, descriptor):
        out, _ = apply(state.params, collector.normalize(state.aux, obs), task_id, descriptor)
        return dist.mode(out, state.params.get("log_std"))

    return Trainer(init=init, update=update, act=act, parts=PPOParts(collector, learning))


def split_keys(state: TrainState):
    """An update's keys `[4, 2]`: the next state's, the rollout's, the minibatch order's, BC's."""
    return jax.random.split(state.key, 4)


@struct.dataclass
class LearnInputs:
    """An update's learning inputs (`Learning.prepare`): the flat samples `data` `{name: [S,
    ...]}` (S = steps x lanes), the statistics `aux` with this batch's value targets, the RL
    loss weight `alpha` `[]` (BC+RL's schedule, else 1) and the epochs' keys `[epochs, 2]`."""

    data: dict
    aux: Any
    alpha: jax.Array
    epoch_keys: jax.Array


class Learning(NamedTuple):
    """A PPO trainer's learning in pieces: `prepare(state, family, collected, keys) ->
    LearnInputs`; per epoch `epoch_batches(inputs, key_epoch) -> (batches [M, S / M, ...], keys
    [M, 2])`; per minibatch `minibatch((params, opt_state), batch, key, family, alpha) ->
    ((params, opt_state), stats)`; `finish(state, collected, inputs, keys, params, opt_state,
    stats [E, M]) -> (state, metrics)`. `learn` runs them for one population; `learn_together`
    runs two trainers' minibatch steps in one loop. `unroll`: the minibatch scan's (`lax.scan`).
    `loss(params, batch, family, alpha, key, count=None, penalty_scale=1.0) -> (loss, stats)`:
    the minibatch loss that `minibatch` differentiates (`ppo_loss`'s `count`; `penalty_scale`
    weighs the head penalty) and `optimizer` the transformation it steps with, for
    `learn_together`'s stacked steps. `stack_key`: hashable; a generalist's and a specialist's
    learning with equal keys (same config, policy and spaces; the default optimizer; no BC term;
    a policy whose specialist embeds in the generalist's params, `PolicyConfig.embeds_specialist`)
    can step both populations as one batch; None: never. `stack`: whether they do (the generalist's
    `Learning` decides). Off by default: on the CPU the stacked batch's extra arithmetic costs
    more than the kernels it saves, and on a GPU, where it is meant to save kernel launches, it
    is not measured yet (benchmarks/RESULTS.md, `bench_learn.py`)."""

    epochs: int
    minibatches: int
    prepare: Callable
    epoch_batches: Callable
    minibatch: Callable
    finish: Callable
    unroll: int = 1
    loss: Callable | None = None
    optimizer: Any = None
    stack_key: Any = None
    stack: bool = False

    def learn(self, state: TrainState, family: TaskFamily, collected: Rollout, keys):
        """The update after the rollout: `collected` = `collector.collect`'s, `keys` =
        `split_keys(state)`; `epochs` x `minibatches` steps (`lax.scan` over both)."""
        inputs = self.prepare(state, family, collected, keys)

        def epoch(carry, key_epoch):
            batches, keys_mb = self.epoch_batches(inputs, key_epoch)
            step = lambda c, x: self.minibatch(c, x[0], x[1], family, inputs.alpha)
            return jax.lax.scan(step, carry, (batches, keys_mb), unroll=self.unroll)

        (params, opt_state), stats = jax.lax.scan(epoch, (state.params, state.opt_state), inputs.epoch_keys)
        return self.finish(state, collected, inputs, keys, params, opt_state, stats)


def learn_together(gen: Learning, spec: Learning, gen_state: TrainState, spec_state: TrainState,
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
    stacked = Stacked.of(gen, spec, gen_state, spec_state, in_g, in_s, family.n_tasks)
    if stacked is not None:
        ((params_g, opt_g), (params_s, opt_s)), (stats_g, stats_s) = stacked.learn(gen_state, spec_state, in_g, in_s)
        return (gen.finish(gen_state, collected_gen, in_g, keys_gen, params_g, opt_g, stats_g),
                jax.vmap(spec.finish)(spec_state, collected_spec, in_s, keys_spec, params_s, opt_s, stats_s))
    step_spec = jax.vmap(spec.minibatch)

    def epoch(carry, keys):
        batches_g, mb_g = gen.epoch_batches(in_g, keys[0])
        batches_s, mb_s = jax.vmap(spec.epoch_batches)(in_s, keys[1])  # [N, M, ...]

        def step(carry, x):
            carry_g, stats_g = gen.minibatch(carry[0], x[0], x[1], family, in_g.alpha)
            carry_s, stats_s = step_spec(carry[1], x[2], x[3], singles, in_s.alpha)
            return (carry_g, carry_s), (stats_g, stats_s)

        return jax.lax.scan(step, carry, (batches_g, mb_g, lead(batches_s, 1), lead(mb_s, 1)), unroll=gen.unroll)

    init = ((gen_state.params, gen_state.opt_state), (spec_state.params, spec_state.opt_state))
    ((params_g, opt_g), (params_s, opt_s)), (stats_g, stats_s) = jax.lax.scan(
        epoch, init, (in_g.epoch_keys, lead(in_s.epoch_keys, 1)))
    return (gen.finish(gen_state, collected_gen, in_g, keys_gen, params_g, opt_g, stats_g),
            jax.vmap(spec.finish)(spec_state, collected_spec, in_s, keys_spec, params_s, opt_s, lead(stats_s, 2)))


@dataclasses.dataclass(frozen=True)
class Stacked:
    """`learn_together`'s minibatch steps with both populations as one stacked batch of 2N
    members, so that each step is one set of batched kernels instead of two: the generalist
    split into N shards of a specialist's minibatch size (its params broadcast, its gradient
    their sum, each shard's loss divided by the whole minibatch's sample count) and the N
    specialists, whose params are zero-padded into the generalist's shapes. The padded
    entries meet zero inputs (a zero context encoder gives z = 0), so the generalist's net
    computes the specialist's function with it and their gradients are exactly 0; the
    optimizer (vmapped over the generalist and the N specialists) keeps them at 0 (Adam's
    update of a zero gradient from zero moments is 0), and they are cropped off after the
    loop. The arithmetic is the separate steps' up to float32 reassociation.

    `of` gives None where that is not wanted (`Learning.stack`) or does not apply: different
    `stack_key`s, or a generalist's minibatch that is not N times a specialist's."""

    gen: Learning
    spec: Learning
    n: int
    spec_b: int  # samples in a specialist's minibatch

    @classmethod
    def of(cls, gen: Learning, spec: Learning, gen_state: TrainState, spec_state: TrainState,
           in_g: "LearnInputs", in_s: "LearnInputs", n: int):
        """The stacked steps of `gen` and `spec` (`learn_together`'s arguments, `prepare`d), or None."""
        if not gen.stack or gen.stack_key is None or gen.stack_key != spec.stack_key:  # (the key holds the loop sizes)
            return None
        spec_b = jax.tree.leaves(in_s.data)[0].shape[1] // spec.minibatches
        if jax.tree.leaves(in_g.data)[0].shape[0] // gen.minibatches != n * spec_b:
            return None
        if not (fits_into(spec_state.params, gen_state.params, 1) and fits_into(spec_state.opt_state, gen_state.opt_state, 1)):
            return None
        return cls(gen, spec, n, spec_b)

    def learn(self, gen_state: TrainState, spec_state: TrainState, in_g: "LearnInputs", in_s: "LearnInputs"):
        """Both populations' `epochs` x `minibatches` steps -> (((gen params, opt state), (the
        specialists' `[N]`)), (gen stats `[E, M]`, the specialists' `[N, E, M]`))."""
        gen, n, spec_b = self.gen, self.n, self.spec_b
        stack = lambda g, s: jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), g, pad_into(s, g, 1))
        init = (stack(gen_state.params, spec_state.params), stack(gen_state.opt_state, spec_state.opt_state))
        alpha = jnp.concatenate([jnp.broadcast_to(in_g.alpha, (n,)), in_s.alpha])

        def epoch(carry, keys):
            batches_g, _ = gen.epoch_batches(in_g, keys[0])                         # [M, n * b, ...]
            batches_s, _ = jax.vmap(self.spec.epoch_batches)(in_s, keys[1])          # [N, M, b, ...]
            members = jax.tree.map(lambda g, s: jnp.concatenate(
                [g.reshape((g.shape[0], n, spec_b) + g.shape[2:]), jnp.moveaxis(s, 0, 1)], axis=1), batches_g, batches_s)
            return jax.lax.scan(lambda c, b: self.step(c, b, alpha), carry, members, unroll=gen.unroll)

        (params, opt), (stats_g, stats_s) = jax.lax.scan(
            epoch, init, (in_g.epoch_keys, jnp.moveaxis(in_s.epoch_keys, 1, 0)))
        first = lambda tree: jax.tree.map(lambda x: x[0], tree)
        rest = lambda tree, like: crop_to(jax.tree.map(lambda x: x[1:], tree), like, 1)
        stats_s = jax.tree.map(lambda x: jnp.moveaxis(x, 2, 0), stats_s)
        return (((first(params), first(opt)), (rest(params, spec_state.params), rest(opt, spec_state.opt_state))),
                (stats_g, stats_s))

    def step(self, carry, batch, alpha):
        """One minibatch step of both populations: `carry` = (params, opt state) stacked `[1 + N]`
        (the generalist first), `batch` leaves `[2N, b, ...]` (its N shards, then the N
        specialists'), `alpha [2N]`."""
        gen, n = self.gen, self.n
        params, opt_state = carry
        own = batch["valid"].sum(-1)
        count = jnp.concatenate([jnp.broadcast_to(own[:n].sum(), (n,)), own[n:]])
        scale = jnp.concatenate([jnp.full((n,), 1.0 / n), jnp.ones((n,))])  # the head penalty once per population
        members = lambda p: jax.tree.map(lambda x: jnp.concatenate([jnp.broadcast_to(x[:1], (n,) + x.shape[1:]), x[1:]]), p)

        def total(p):
            loss, stats = jax.vmap(gen.loss, in_axes=(0, 0, None, 0, None, 0, 0))(members(p), batch, None, alpha, None,
                                                                                  count, scale)
            return loss.sum(), {**stats, "loss": loss}

        (_, stats), grads = jax.value_and_grad(total, has_aux=True)(params)
        updates, opt_state = jax.vmap(gen.optimizer.update)(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        norms, flags = jax.vmap(optax.tree.norm)(grads), jax.vmap(nonfinite_flag)(opt_state)
        stats_g = {**{k: v[:n].sum() for k, v in stats.items()}, "grad_norm": norms[0], "nonfinite": flags[0]}
        stats_s = {**{k: v[n:] for k, v in stats.items()}, "grad_norm": norms[1:], "nonfinite": flags[1:]}
        return (params, opt_state), (stats_g, stats_s)


class PPOParts(NamedTuple):
    """A PPO trainer's update in two halves (`Trainer.parts`): `collector.collect`, then
    `learning.learn(state, family, collected, split_keys(state))`. `make_population` uses them
    to play the generalist's and the specialists' lanes together (`collect_together`) and to
    learn in one loop (`learn_together`)."""

    collector: Collector
    learning: Learning

    def update_with(self, specialist: "PPOParts", gen_state: TrainState, spec_state: TrainState,
                    family: TaskFamily):
        """Both populations' update with one rollout (`collect_together`) and, where their epochs and
        minibatches match, one loop of minibatch steps (`learn_together`); None where that does
        not apply (several embodiments, a mesh of several devices, other envs), so the caller
        updates them one after the other."""
        gen, spec = self.collector, specialist.collector
        if not (gen.env is spec.env and gen.length == spec.length and is_unsharded(gen.shard)
                and is_unsharded(spec.shard) and len(lane_groups(gen.env, family, gen.episodes)) == 1):
            return None
        keys_gen, keys_spec = split_keys(gen_state), jax.vmap(split_keys)(spec_state)
        collected_gen, collected_spec = collect_together(gen, spec, gen_state, spec_state, family,
                                                         keys_gen[1], keys_spec[:, 1])
        mine, theirs = self.learning, specialist.learning
        if (mine.epochs, mine.minibatches) == (theirs.epochs, theirs.minibatches):
            return learn_together(mine, theirs, gen_state, spec_state, family, collected_gen, collected_spec,
                                  keys_gen, keys_spec)
        return (mine.learn(gen_state, family, collected_gen, keys_gen),
                jax.vmap(theirs.learn)(spec_state, family.singletons(), collected_spec, keys_spec))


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

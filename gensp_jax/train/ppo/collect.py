"""PPO's rollout collection: `Collector` plays a family's lanes with the stochastic policy,
whole episodes from reset or the next steps of episodes carried between updates
(`RolloutCarry`), each embodiment group as its own vmapped batch, the actor alone at each step
and a separate critic once on all the steps' observations after the last. Its pieces of one
step (`decide`, `advance`, ...) let `population.collect_together` play two populations' lanes
with one env step per time step."""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax.sharding import no_sharding
from gensp_jax.tasks.base import Env, TaskFamily
from gensp_jax.tasks.embodiment import concat_groups, group_key
from gensp_jax.train.ppo.config import PPOConfig
from gensp_jax.train.ppo.networks import PPOAux, obs_stats
from gensp_jax.train.rollout import LaneGroup, lane_groups, lane_tasks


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
        return obs_stats().normalize(obs, aux.obs, max_abs_value=10.0)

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
        pass all N here with a vmapped `restart_ended` (`population.collect_together`): a cond inside the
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

    # The pieces of one step, so that `population.collect_together` can play two populations' lanes with one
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

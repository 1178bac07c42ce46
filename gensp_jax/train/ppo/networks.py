"""PPO's actor-critic (`make_networks`), its action distribution, and the normalizers of its
inputs and its critic's outputs (`PPOAux`: observation and per-task value-target statistics)."""

from __future__ import annotations

import contextlib
import io
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from gensp_jax.policies.distributions import Categorical, Gaussian
from gensp_jax.policies.networks import PolicyConfig
from gensp_jax.tasks.base import Env
from gensp_jax.train.ppo.config import PPOConfig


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


def obs_stats():
    """brax's running statistics, imported on use (its import chain prints a line about an
    optional mujoco-warp backend; keep that out of our output)."""
    with contextlib.redirect_stdout(io.StringIO()):
        from brax.training.acme import running_statistics
    return running_statistics


def distribution_for(env: Env, cfg: PPOConfig):
    """Categorical for envs with discrete actions (`env.n_actions`), else a (tanh-)Gaussian over
    `act_dim`. With a state-dependent std, `init_log_std` is added to the network's log-std
    output (which starts near 0), so both parametrizations start from the same std."""
    if env.n_actions:
        return Categorical(env.n_actions)
    offset = cfg.init_log_std if cfg.log_std == "state_dependent" else 0.0
    return Gaussian(env.act_dim, tanh=cfg.tanh, scale=cfg.action_scale, log_std_offset=offset)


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
    n_actions = env.n_actions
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

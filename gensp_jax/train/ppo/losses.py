"""PPO's pure pieces: generalized advantage estimates, advantage normalization and the clipped
surrogate + value loss - entropy bonus of one minibatch."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gensp_jax.train.ppo.config import PPOConfig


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


def ppo_loss(dist, apply, params, batch, cfg: PPOConfig):
    """Clipped surrogate + value loss - entropy bonus on a minibatch dict of flat arrays:
    obs `[B, obs_dim]`, task_id, descriptor, action, log_prob, advantage, target `[B]` (the
    value target in the critic's units: normalized when `normalize_value`). Optional: `valid [B]`
    weights samples (0 after an episode terminated), `act_mask [B, act_dim]` keeps padded action
    dimensions out of the log-probabilities and the entropy. Means are over the valid samples.
    -> (loss `[]`, stats {policy_loss, value_loss, entropy, approx_kl, clip_frac})."""
    out, value = apply(params, batch["obs"], batch["task_id"], batch["descriptor"], batch.get("time"))
    log_std = params.get("log_std")
    act_mask = batch.get("act_mask")
    logp = dist.log_prob(out, batch["action"], log_std, act_mask)
    ratio = jnp.exp(logp - batch["log_prob"])
    adv = batch["advantage"]
    valid = batch.get("valid", jnp.ones_like(adv))
    count = jnp.sum(valid)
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

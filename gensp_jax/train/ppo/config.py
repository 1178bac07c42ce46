"""PPO's validated `trainer` group (`name: ppo`), apart so that every piece of the package can
read it without importing the factory."""

from __future__ import annotations

import dataclasses

from gensp_jax.errors import bounded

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

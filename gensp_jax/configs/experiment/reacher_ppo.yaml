# @package _global_
# MJX 2-link reachers, N=8 (the same family as experiment=reacher), by PPO: its exploration
# noise gets past the local optima that backpropagation through the arm settles in (docs/results.md,
# "the single-embodiment smooth families at N=8").
defaults:
  - override /family: reacher
  - override /policy: physics_mlp
  - override /trainer: ppo

name: reacher_ppo
budget:
  mode: matched_per_task
  episodes_per_task: 128
trainer:
  updates: 200
  minibatches: 8
  lr: 0.001
  max_grad_norm: 1.0
  init_log_std: -0.5
eval:
  episodes: 256

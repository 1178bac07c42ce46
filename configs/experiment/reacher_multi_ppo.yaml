# @package _global_
# 2-link and 3-link reachers, N=8 (the same family as experiment=reacher_multi), by PPO: its
# exploration noise gets past the local optima that backpropagation through the arms settles in
# (RESULTS.md, "several embodiments").
defaults:
  - override /family: reacher_multi
  - override /policy: physics_mlp
  - override /trainer: ppo

name: reacher_multi_ppo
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

# @package _global_
# 2-link and 3-link reachers, N=8 (the same family as experiment=reacher_multi), by PPO: its
# exploration noise gets past the local optima that backpropagation through the arms settles in
# (docs/results.md, "Several embodiments"). The exploration noise is an output of the network, so the
# generalist's std depends on the arm and target: with one log-std vector shared by all tasks it
# stopped exploring two 3-link tasks early (3-link group 11.4% below its specialists, 0.75% here).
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
  log_std: state_dependent
  init_log_std: 0.0
eval:
  episodes: 256

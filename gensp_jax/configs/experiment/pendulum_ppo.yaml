# @package _global_
# MJX pendulum swing-up, N=8, by PPO (the same family as experiment=pendulum).
defaults:
  - override /family: pendulum
  - override /policy: physics_mlp
  - override /trainer: ppo

name: pendulum_ppo
budget:
  mode: matched_per_task
  episodes_per_task: 128
trainer:
  updates: 200
  minibatches: 8
  lr: 0.001
  init_log_std: -0.5
eval:
  episodes: 256

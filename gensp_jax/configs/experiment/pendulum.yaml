# @package _global_
# MJX pendulum swing-up, N=8 (mass, length, damping), by differentiable rollouts through MJX
# with truncated backpropagation windows (the swinging pendulum's gradients explode over the
# full horizon).
defaults:
  - override /family: pendulum
  - override /policy: physics_mlp
  - override /trainer: diffrollout

name: pendulum
budget:
  mode: matched_per_task
  episodes_per_task: 32
trainer:
  updates: 300
  lr: 0.003
  max_grad_norm: 1.0
  window: 20
eval:
  episodes: 256

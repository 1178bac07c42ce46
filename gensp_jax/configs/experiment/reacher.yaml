# @package _global_
# MJX 2-link reacher, N=8 (link lengths, masses, a target per task: goal-conditioned), by
# differentiable rollouts through MJX.
defaults:
  - override /family: reacher
  - override /policy: physics_mlp
  - override /trainer: diffrollout

name: reacher
budget:
  mode: matched_per_task
  episodes_per_task: 32
trainer:
  updates: 200
  lr: 0.003
  max_grad_norm: 1.0
  window: 0
eval:
  episodes: 256

# @package _global_
# Several embodiments: 4 two-link and 4 three-link reachers (lengths, masses, targets per task).
# One descriptor-conditioned generalist over the common padded spaces against 8 specialists
# (each arm's specialists its own vmapped group), by differentiable rollouts through MJX. The
# report's `embodiments` section states each arm's generalist return against its specialists.
defaults:
  - override /family: reacher_multi
  - override /policy: physics_mlp
  - override /trainer: diffrollout

name: reacher_multi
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

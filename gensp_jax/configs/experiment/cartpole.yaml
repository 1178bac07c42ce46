# @package _global_
# MJX cart-pole balance, N=8 (pole length, pole mass, cart mass): a descriptor-conditioned
# generalist against 8 specialists by differentiable rollouts through MJX (truncated windows).
defaults:
  - override /family: cartpole
  - override /policy: physics_mlp
  - override /trainer: diffrollout

name: cartpole
budget:
  mode: matched_per_task
  episodes_per_task: 32
trainer:
  updates: 200
  lr: 0.003
  max_grad_norm: 1.0
  window: 25
eval:
  episodes: 256

# @package _global_
# brax's MJX hopper, N=8 (torso mass, friction), PPO: a descriptor-conditioned generalist
# against 8 specialists. Contact-rich: run on the GPU.
defaults:
  - override /family: hopper
  - override /policy: physics_mlp
  - override /trainer: ppo

name: hopper
budget:
  mode: matched_per_task
  episodes_per_task: 256
trainer:
  updates: 100
  epochs: 4
  minibatches: 8
  lr: 0.0003
  normalize_obs: true
  reward_scale: 0.1
eval:
  episodes: 64

# @package _global_
# The MATLAB study (section 9): specialist LQR gains and the averaged-model "generalist LQR",
# beside a learned descriptor-conditioned generalist and learned specialists.
defaults:
  - override /family: joint2
  - override /policy: descriptor_mlp
  - override /trainer: diffrollout

name: joint_lqr
budget:
  mode: matched_per_task
  episodes_per_task: 32
trainer:
  updates: 400
  lr: 0.01

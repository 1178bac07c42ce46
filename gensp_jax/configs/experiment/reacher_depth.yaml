# @package _global_
# MJX 2-link reachers, N=8, that see their target only in a 16x16 depth image (ray cast by MJX
# inside the traced step); a target per episode, link lengths and masses per task. PPO over a
# conv encoder (policy=depth_cnn; policy=instruction_cnn reads each task's sentence instead of
# its descriptor), the critic a second head on the actor's encoder. The hybrid (the trained
# generalist's frozen encoder with a head per task) trains after the first phase. The study and
# its figures: docs/results.md, "Perception and instruction contexts".
defaults:
  - override /family: reacher_depth
  - override /policy: depth_cnn
  - override /trainer: ppo

name: reacher_depth
budget:
  mode: matched_per_task
  episodes_per_task: 32
populations:
  hybrid: true
  hybrid_updates: 60
trainer:
  updates: 120
  minibatches: 4
  lr: 0.001
  max_grad_norm: 1.0
  init_log_std: -0.5
  share_encoder: true
run:
  chunk_updates: 20
eval:
  episodes: 256

# @package _global_
# Problem 3 (negative transfer): with policy=no_context the generalist's mean return is 1/2
# whatever it learns; with the default task-id context it reaches the specialists.
defaults:
  - override /family: bandit
  - override /policy: lab_mlp
  - override /trainer: ppo

name: bandit
budget:
  mode: matched_per_task
  episodes_per_task: 64
trainer:
  updates: 100
  minibatches: 2
  lr: 0.01
  ent_coef: 0.0
run:
  chunk_updates: 20

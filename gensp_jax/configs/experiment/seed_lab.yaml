# @package _global_
# The lesson's Python lab (section 6): N=5 scalar joints, a task-id generalist (embedding 4,
# 32 tanh units) against 5 specialists of the same net, each specialist seeing as many episodes
# of its task per update as the generalist sees of that task.
defaults:
  - override /family: scalar_linear
  - override /policy: lab_mlp
  - override /trainer: diffrollout

name: seed_lab
budget:
  mode: matched_per_task
  episodes_per_task: 32
run:
  checkpoint_every_chunks: 10

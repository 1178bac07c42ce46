# @package _global_
# PPO on the lab's family (seed lab defaults: N=5, a_i = linspace(0.8, 1.1, 5)), both populations
# against the exact Riccati optimum. The descriptor-conditioned policy carries a linear feedback
# path whose gain depends on the context (policy.linear_skip): on a=1.1 the open loop grows 117x
# in 50 steps, and a tanh MLP alone saturates at those states and stalls the generalist there.
defaults:
  - override /family: scalar_linear
  - override /policy: descriptor_mlp
  - override /trainer: ppo

name: seed_lab_ppo
policy:
  linear_skip: true
trainer:
  updates: 600
  lr: 0.001
budget:
  mode: matched_per_task
  episodes_per_task: 256

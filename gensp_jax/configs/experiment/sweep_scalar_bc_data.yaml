# @package _global_
# Regret vs the data budget n at several N (section 3's sqrt(d/n) and sqrt(dN/n)): behavior
# cloning on the lab's family, n in {64, 256, 1024} demonstrations split n/N per task, N in
# {1, 8, 64}, 3 seeds: 27 points. Budgets 4x apart train as separate programs (padding the
# small budgets to the large one would waste compute); the points of one budget share one.
#   gensp-sweep experiment=sweep_scalar_bc_data && gensp-sweep-report sweeps/sweep_scalar_bc_data
defaults:
  - sweep_scalar_bc
  - _self_

name: sweep_scalar_bc_data
hydra:
  sweeper:
    params:
      family.n_tasks: 1,8,64
      trainer.demos_total: 64,256,1024
      seed: 0,1,2

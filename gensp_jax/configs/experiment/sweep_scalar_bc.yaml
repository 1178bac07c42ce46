# @package _global_
# Section 3's study: behavior cloning on the lab's family at a FIXED total budget of n = 64
# expert demonstrations (trainer.demos_total), n_i = n / N per task, for N = 1..64 and 3 seeds
# (each seed also draws its own demonstrations). A descriptor-conditioned generalist (it sees
# the task parameter a) against N specialists of the same net; held-out a on a grid from 0.65
# to 1.25 (interpolation inside [0.8, 1.1], extrapolation outside).
#   gensp-sweep experiment=sweep_scalar_bc                # vmapped: 21 points, one program
#   gensp-train -m experiment=sweep_scalar_bc             # Hydra multirun: one job per point
#   gensp-sweep-report sweeps/sweep_scalar_bc
defaults:
  - override /family: scalar_linear
  - override /policy: descriptor_mlp
  - override /trainer: bc

name: sweep_scalar_bc
family:
  heldout_a: [0.65, 0.7, 0.75, 0.85, 0.95, 1.05, 1.15, 1.2, 1.25]
trainer:
  demos_total: 64
  data_seed: ${seed}
eval:
  episodes: 512
run:
  chunk_updates: 100
  checkpoint_every_chunks: 1
  progress: false
  plots: false
# gensp-train -m writes one run directory per point here (run_dir's default: the job's own);
# gensp-sweep uses the same layout.
hydra:
  sweep:
    dir: sweeps/${name}
    subdir: ${hydra:job.override_dirname}
  job:
    config:
      override_dirname:
        exclude_keys: [experiment, run_dir]
  sweeper:
    params:
      family.n_tasks: 1,2,4,8,16,32,64
      seed: 0,1,2

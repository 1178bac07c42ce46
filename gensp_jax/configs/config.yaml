# Composed by Hydra: `gensp-train experiment=NAME [group=option] [key=value] run_dir=DIR`.
defaults:
  - family: scalar_linear
  - policy: lab_mlp
  - trainer: diffrollout
  - _self_
  - experiment: seed_lab
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

name: default
seed: 0
# An existing run_dir with the same training config is resumed; a different one is refused.
run_dir: runs/${name}/${now:%Y%m%d-%H%M%S}

budget:
  mode: matched_per_task      # matched_per_task | matched_total
  episodes_per_task: 32       # matched_per_task: each specialist and the generalist per task
  episodes_per_update: null   # matched_total: the generalist's total, split over the N tasks

populations:
  dr_generalist: false        # also train the domain-randomization generalist (context none, a task
                              # drawn per episode from family.train_distribution: uniform | tasks)

run:
  chunk_updates: 20           # updates per jitted chunk (one host round-trip each)
  checkpoint_every_chunks: 5
  keep_checkpoints: 2
  progress: true
  plots: true
  compilation_cache: ~/.cache/gensp_jax/xla   # null disables JAX's persistent compile cache
  program_cache: ~/.cache/gensp_jax/programs  # traced programs (jax.export): a rerun skips tracing; null disables
  program_cache_max_mb: 2048  # least recently used programs go past this; null: no limit

mesh:                         # scale-out over devices (README: "Several devices and hosts")
  devices: 1                  # 1 | k (the first k devices) | all (every visible device, every host's)
  tasks: auto                 # devices on the specialists' task axis (a divisor of devices); auto:
                              # gcd(n_tasks, devices). The rest split each specialist's episodes;
                              # the generalist's episodes split over all devices.
  distributed: false          # several hosts: call jax.distributed.initialize() first
  coordinator_address: null   # host:port of process 0; null: auto-detected (SLURM, Cloud TPU, ...)
  num_processes: null         # null: auto-detected
  process_id: null            # null: auto-detected

eval:
  episodes: 4096              # per task
  seed: 1234

hydra:
  run:
    dir: ${run_dir}
  sweep:
    dir: multirun/${name}/${now:%Y%m%d-%H%M%S}
    subdir: ${hydra.job.num}
  output_subdir: null
  job:
    chdir: false

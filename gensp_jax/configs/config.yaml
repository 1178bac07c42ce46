# Composed by Hydra: `gensp-train experiment=NAME [group=option] [key=value] run_dir=DIR`.
defaults:
  - family: scalar_linear
  - policy: lab_mlp
  - trainer: diffrollout
  - logger: jsonl
  - _self_
  - experiment: seed_lab
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

name: default
seed: 0
# An existing run_dir with the same training config is resumed; a different one is refused.
# Default: Hydra's output directory of the job, hydra.run.dir (one run) or
# hydra.sweep.dir/hydra.sweep.subdir (each job of a -m multirun).
run_dir: ${hydra:runtime.output_dir}

budget:
  mode: matched_per_task      # matched_per_task | matched_total
  episodes_per_task: 32       # matched_per_task: each specialist and the generalist per task
  episodes_per_update: null   # matched_total: the generalist's total, split over the N tasks

populations:
  dr_generalist: false        # also train the domain-randomization generalist (context none, a task
                              # drawn per episode from family.train_distribution: uniform | tasks)
  hybrid: false               # then train per-task heads on the trained generalist's frozen encoder
  hybrid_updates: null        # the hybrid's updates after the first phase (null: trainer.updates)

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
    dir: runs/${name}/${now:%Y%m%d-%H%M%S}
  sweep:                     # -m: job k of a multirun in multirun/<name>/<time>/k
    dir: multirun/${name}/${now:%Y%m%d-%H%M%S}
    subdir: ${hydra.job.num}
  output_subdir: .hydra      # RUN_DIR/.hydra/: config.yaml, hydra.yaml, overrides.yaml; null: none
  job:
    name: gensp-train
    chdir: false
  runtime:
    output_dir: ${..run.dir}  # hydra.run.dir until Hydra sets a job's own (one run; --cfg job --resolve)
  help:
    app_name: gensp-train
    header: |
      gensp-train: train a generalist policy and N specialists on a family of N tasks in one compiled
      program, evaluate both (against exact oracles where the math allows), print the table and
      write the run directory (report.json, metrics.jsonl, checkpoints/, plots, .hydra/).

        gensp-train [experiment=NAME] [GROUP=OPTION ...] [KEY=VALUE ...] [run_dir=DIR]
        gensp-train -m seed=0,1,2 [...]   a Hydra multirun: one job per point, each in hydra.sweep.dir/<job number>
        gensp-train --cfg job [...]       print the composed config and exit (--resolve, --package KEY)
        gensp-train --info [...]          the config search path and defaults tree
    footer: |
      Bad input is one line on stderr and exit status 2, before anything is built or written.
      A directory of your own configs joins with hydra.searchpath=[file:///path/to/configs].
      --hydra-help: Hydra's own flags and groups (hydra/launcher=submitit_slurm runs -m on SLURM).
    template: |
      ${hydra.help.header}
      == Config groups (GROUP=OPTION; logger takes several: logger=[tensorboard,wandb]) ==
      $APP_CONFIG_GROUPS
      == Keys (KEY=VALUE; the defaults in gensp_jax/configs/config.yaml) ==
        name                         the experiment's name (experiment=NAME sets it); names the default directories
        seed                         seed of the initial parameters and of training
        run_dir                      the run directory; default hydra.run.dir = runs/<name>/<time>, under -m each
                                     job's own hydra.sweep.dir/hydra.sweep.subdir. The same training config in an
                                     existing one resumes it; a different one is refused
        family.*                     the task family: family=OPTION, then its keys (family.n_tasks=16, ...)
        policy.*                     encoder, context, head of the networks: policy=OPTION, then its keys
        trainer.*                    the algorithm and its hyperparameters (trainer.updates, trainer.lr, ...)
        logger.*                     where metrics go besides RUN_DIR/metrics.jsonl (always written)
        budget.mode                  matched_per_task | matched_total: how the two populations' data are matched
        budget.episodes_per_task     matched_per_task: episodes of each task per update, for each specialist and
                                     for the generalist
        budget.episodes_per_update   matched_total: the generalist's episodes per update, split over the N tasks
        populations.dr_generalist    also train the domain-randomization generalist (context none, tasks drawn
                                     from family.train_distribution)
        populations.hybrid           then per-task heads on the trained generalist's frozen encoder (a third
                                     population, same trainer and budget as the specialists)
        populations.hybrid_updates   the hybrid's updates after the first phase (null: trainer.updates)
        run.chunk_updates            updates per jitted chunk (one host round-trip each); divides trainer.updates
        run.checkpoint_every_chunks  chunks between checkpoints
        run.keep_checkpoints         checkpoints kept
        run.progress                 a progress line per chunk
        run.plots                    write the PNG plots
        run.compilation_cache        JAX's persistent compile cache directory (null: none)
        run.program_cache            traced programs (jax.export): a rerun skips tracing (null: none)
        run.program_cache_max_mb     least recently used programs go past this size (null: no limit)
        mesh.devices                 1 | k | all: the devices the run is sharded over
        mesh.tasks                   devices on the specialists' task axis (auto: gcd(N, devices))
        mesh.distributed             several hosts: jax.distributed.initialize() first, with
                                     mesh.coordinator_address, mesh.num_processes, mesh.process_id (null: detected)
        eval.episodes                evaluation episodes per task
        eval.seed                    seed of the evaluation episodes

      == The composed config (with this command line's overrides) ==
      $CONFIG
      ${hydra.help.footer}

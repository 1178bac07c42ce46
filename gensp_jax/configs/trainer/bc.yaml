# Behavior cloning: full-batch (batch_size 0) Adam on -log pi(a_demo | o, c) of expert demos.
name: bc
updates: 500
lr: 0.003
lr_schedule: cosine
lr_final_fraction: 0.01
max_grad_norm: 1.0
batch_size: 0
init_log_std: -1.0
demos_per_task: 64          # an int, or one int per task (data-limited tasks)
demos_total: 0               # > 0: a fixed total n of demos, n/N per task (overrides demos_per_task)
data_seed: 0
dataset: null               # a demos.npz (gensp_jax.demos v1) to load instead of generating
expert_run: null            # or record them from the trained specialists of a finished run dir
max_consecutive_nonfinite: 10

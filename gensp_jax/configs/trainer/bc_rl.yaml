# BC+RL: PPO whose minibatch steps also descend the BC loss of expert demonstrations.
name: bc_rl
updates: 300
epochs: 4
minibatches: 4
lr: 0.003
lr_schedule: cosine
lr_final_fraction: 0.001
max_grad_norm: 0.5
gae_lambda: 0.95
clip_eps: 0.2
vf_coef: 0.5
ent_coef: 0.0
log_std: state_independent     # state_independent | state_dependent
init_log_std: -1.0             # the initial log std (state_dependent: added to the net's output)
tanh: false                    # squash Gaussian actions to [-action_scale, action_scale]
action_scale: 1.0
share_encoder: false           # critic as a second head on the actor's encoder
normalize_obs: false           # brax running statistics of observations
normalize_value: true          # per-task moving statistics of value targets
value_stats_decay: 0.9
critic_time: true             # the critic also sees the time elapsed (finite-horizon values)
reward_scale: 1.0
advantage_norm: per_task       # per_task | batch | none
task_sampling: stratified
max_consecutive_nonfinite: 10
demos_per_task: 64
demos_total: 0               # > 0: a fixed total n of demos, n/N per task (overrides demos_per_task)
data_seed: 0
dataset: null
expert_run: null              # a finished run dir whose trained specialists record the demos
bc_batch_size: 1024
alpha_start: 1.0              # L = L_BC + alpha L_RL, alpha linear from start to end
alpha_end: 1.0
bc_pretrain_updates: 0        # BC-only updates first (alpha = 0): "start from the BC parameters"

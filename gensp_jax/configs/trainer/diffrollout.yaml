# Backprop through the dynamics: loss = -mean discounted return; Adam behind a global-norm clip.
name: diffrollout
updates: 200
lr: 0.02
lr_schedule: cosine         # cosine | constant
lr_final_fraction: 0.01
max_grad_norm: 1.0
task_sampling: stratified   # stratified (equal lanes per task) | random (i ~ rho per lane)
max_consecutive_nonfinite: 10
remat: false               # recompute step activations in the backward pass (memory for FLOPs)
unroll: 1                   # time steps per scan iteration (GPU: fewer loop trips and launches)

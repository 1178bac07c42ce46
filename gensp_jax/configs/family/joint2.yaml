# The MATLAB section's second-order joints (section 9), zero-order hold at dt.
name: joint2
n_tasks: 4
dt: 0.05
horizon: 200
gamma: 0.995
q: 1.0
r: 0.1
noise_std: 0.01
x0_std: 1.0
heldout_index: null   # null: half-integer joint indices plus one beyond each end
train_distribution: tasks    # a DR generalist's tasks (populations.dr_generalist): one of the N training tasks per episode

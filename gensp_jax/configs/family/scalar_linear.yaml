# The lesson's Python lab (section 6): x' = a_i x + b u + w, r = -(x^2 + lam u^2).
name: scalar_linear
n_tasks: 5
a_min: 0.8
a_max: 1.1
b: 0.5
lam: 0.1
gamma: 0.99
horizon: 50
noise_std: 0.01
x0_std: 1.0
a_values: null    # a list overrides linspace(a_min, a_max, n_tasks)
heldout_a: null   # null: midpoints between training a's plus one step beyond each end
train_distribution: tasks    # a DR generalist's tasks (populations.dr_generalist): one of the N training tasks per episode

# MJX cart-pole: per task pole length, pole mass and cart mass drawn uniformly from the ranges.
name: cartpole
n_tasks: 8
pole_length: [0.5, 1.5]   # m
pole_mass: [0.05, 0.5]    # kg
cart_mass: [0.5, 2.0]     # kg
start: up                 # up: balance | down: swing-up
horizon: 100
gamma: 0.99
frame_skip: 4
seed: 0
tasks: null               # rows [pole_length, pole_mass, cart_mass]
heldout_tasks: null
n_heldout: 8
train_distribution: uniform  # a DR generalist's tasks (populations.dr_generalist): uniform over the ranges | tasks

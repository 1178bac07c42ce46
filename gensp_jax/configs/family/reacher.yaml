# MJX planar reacher: per task link lengths and masses, and a target (goal-conditioned).
name: reacher
n_tasks: 8
n_links: 2
lengths: [0.6, 1.0]          # m, each link
masses: [0.5, 1.5]           # kg, each link
target_radius: [0.3, 0.85]   # target distance from the base, fraction of the arm's reach
horizon: 50
gamma: 0.99
frame_skip: 4
seed: 0
tasks: null                  # rows [lengths (k), masses (k), target_x, target_y]
heldout_tasks: null
n_heldout: 8
train_distribution: uniform  # a DR generalist's tasks (populations.dr_generalist): uniform over the box the training tasks span | tasks

# MJX pendulum (a uniform rod): per task mass, length, damping drawn uniformly from the ranges.
name: pendulum
n_tasks: 8
mass: [0.5, 1.5]        # kg
length: [0.5, 1.5]      # m
damping: [0.0, 0.2]     # N m s / rad
start: down             # down: swing-up from hanging | up: balance
horizon: 100            # env steps of frame_skip x 0.01 s
gamma: 0.99
frame_skip: 4
seed: 0                 # the draw of the training tasks (held-out: seed + 1)
tasks: null             # rows [mass, length, damping] override the draw
heldout_tasks: null
n_heldout: 8
train_distribution: uniform  # a DR generalist's tasks (populations.dr_generalist): uniform over the ranges | tasks

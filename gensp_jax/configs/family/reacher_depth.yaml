# MJX planar reacher that sees its target in a depth image (ray cast inside the traced step):
# per task link lengths and masses; the target is drawn per EPISODE and shown only in the image.
name: reacher_depth
n_tasks: 8
links: [2]                   # arms: [2] or [3] (one arm), [2, 3] (both, N / 2 tasks each, padded spaces)
lengths: [0.6, 1.0]          # m, each link (at most 1 m: the camera sees the reach of k such links)
masses: [0.5, 1.5]           # kg, each link
target_radius: [0.3, 0.85]   # target distance from the base per episode, fraction of the arm's reach
observation: depth           # depth: joints + depth image (no target coordinates) | target: joints + tip - target
width: 16                    # depth image width, pixels (16..64, >= height)
height: 16                   # depth image height, pixels (16..64)
horizon: 50
gamma: 0.99
frame_skip: 4
seed: 0
tasks: null                  # one arm only: rows [lengths (k), masses (k)]
heldout_tasks: null
n_heldout: 8
train_distribution: uniform  # a DR generalist's tasks (populations.dr_generalist): uniform over the declared ranges | tasks

# MJX reachers of two embodiments in one family: 2-link and 3-link arms (N / 2 tasks each), link
# lengths, masses and a target per task, in the common padded spaces of the 3-link arm. Each
# arm's lanes are stepped as their own vmapped batch; the descriptor includes n_links.
name: reacher_multi
n_tasks: 8
links: [2, 3]
lengths: [0.6, 1.0]          # m, each link
masses: [0.5, 1.5]           # kg, each link
target_radius: [0.3, 0.85]   # target distance from the base, fraction of the arm's reach
horizon: 50
gamma: 0.99
frame_skip: 4
seed: 0
n_heldout: 8
train_distribution: uniform  # unused: a DR generalist over several embodiments is refused

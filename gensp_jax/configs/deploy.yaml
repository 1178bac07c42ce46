# The deployment router's thresholds and per-task facts (gensp-compare; see gensp_jax/deploy/router.py).
# Override any key on the command line: `gensp-compare RUN_DIR deploy.floor=[null,null,-1.2]`.

# Problem 4's "prefer the generalist for simplicity": a task keeps the generalist while its
# regret against the specialist, (J_spec - J_gen) / |J*|, is at most this fraction.
max_regret_rel: 0.05
# Problem 4's "is data limited?": a task with fewer episodes (or demonstrations) than this for
# its specialist is served by the generalist (transfer) -- "only tens of trials" in the lesson.
min_specialist_data: 20
# Problem 4's "are dynamics similar?": a task whose descriptor lies farther from its nearest
# other task than this many times the family's median nearest-task distance has dynamics unlike
# the rest and gets its specialist (unless that specialist is worse by more than max_regret_rel).
max_dissimilarity: 3.0
# Level of the bootstrap intervals; safety-critical tasks are decided on their lower bounds.
confidence: 0.95
# Per-task facts: one value for all tasks, or a list with one entry per training task.
floor: null        # return floor J_i >= floor (problem 5's worst-case criterion); null: none
safety: false      # safety-critical: decide on the interval's lower bound, not the mean
data: null         # episodes/demos available to a task's specialist; null: what the run trained on

# brax's MJX hopper (contacts) through the brax adapter: per task torso mass and friction.
name: hopper
n_tasks: 8
torso_mass: [2.5, 5.0]   # kg (model: 3.67)
friction: [0.6, 1.2]     # sliding friction of every geom (model: 0.9 legs, 1.0 floor)
horizon: 200
gamma: 0.99
seed: 0
tasks: null              # rows [torso_mass, friction]
heldout_tasks: null
n_heldout: 8
solver_iterations: null  # MJX constraint-solver caps (null: the model's 100 / 50); see brax_env
ls_iterations: null
train_distribution: uniform  # a DR generalist's tasks (populations.dr_generalist): uniform over the box the training tasks span | tasks

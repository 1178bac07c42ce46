# A MuJoCo Playground env as N tasks (pip install -e ".[playground]"; README: Your own robot).
name: playground
env: CartpoleBalance      # any registry name; DM Control suite envs work offline
n_tasks: 8
vary: null                # kind:element.attribute -> [low, high], e.g. "body:pole_1.mass": [0.05, 0.5]
                          # (command line: 'family.vary={body.pole_1.mass:[0.05,0.5]}')
horizon: null             # steps per episode; null: the env's episode_length
gamma: 0.99
seed: 0
tasks: null               # rows of values, in the sorted order of the vary names
heldout_tasks: null
n_heldout: 8
obs_keys: null            # a dict observation's keys to flatten, in order; null: all, sorted
config_overrides: null    # the env's Playground config (impl defaults to jax: MJX's JAX implementation)
train_distribution: uniform  # a DR generalist's tasks (populations.dr_generalist): uniform over the ranges | tasks

# Your own MJCF model: gensp-train family=mjcf family.xml=path/to/robot.xml ... (README: Your own robot).
name: mjcf
xml: null                 # the MJCF file (relative: from the working directory)
n_tasks: 8
vary: null                # kind:element.attribute -> [low, high], e.g. "body:upper_arm.mass": [0.5, 1.5]
                          # (command line: 'family.vary={body.upper_arm.mass:[0.5,1.5]}')
reward: null              # reach {site, target}, track {joint, target}, upright {body, axis}, control {weight}
observe: [qpos, qvel]     # qpos, qvel, site:NAME, sensor:NAME
horizon: 100
gamma: 0.99
frame_skip: 1
init_noise: 0.01          # uniform noise on qpos0 and on zero qvel at reset
keyframe: null            # start from this keyframe's qpos instead of qpos0
seed: 0
tasks: null               # rows of values, in the sorted order of the vary names
heldout_tasks: null
xml_sha256: null          # recorded by gensp-train: a file changed since is refused
n_heldout: 8
train_distribution: uniform  # a DR generalist's tasks (populations.dr_generalist): uniform over the ranges | tasks

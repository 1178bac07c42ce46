# Problem 3: K-armed one-step tasks; task i pays 1 for arm i mod K (r_1 = [1, 0], r_2 = [0, 1]).
name: bandit
n_tasks: 2
n_arms: 2
reward_tables: null   # N lists of K mean rewards
noise_std: 0.0
train_distribution: tasks    # a DR generalist's tasks (populations.dr_generalist): one of the N training tasks per episode

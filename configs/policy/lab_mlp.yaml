# The lab's generalist: task-id embedding (dim 4) concatenated to x, one tanh layer of 32.
encoder: []
context: task_id
context_dim: 4
context_hidden: []
head: concat
head_hidden: [32]
activation: tanh
head_penalty: 0.0
linear_skip: false             # linear feedback path obs @ W(context) into the action

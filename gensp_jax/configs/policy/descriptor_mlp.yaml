# Descriptor-conditioned generalist: it can be asked about held-out task parameters.
encoder: []
context: descriptor
context_dim: 8
context_hidden: [16]
head: concat
head_hidden: [32]
activation: tanh
head_penalty: 0.0
linear_skip: false             # linear feedback path obs @ W(context) into the action

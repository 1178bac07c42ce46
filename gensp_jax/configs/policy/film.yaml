# Shared encoder whose features are scaled and shifted by the descriptor (FiLM), then an MLP.
encoder: [32]
context: descriptor
context_dim: 8
context_hidden: [16]
head: film
head_hidden: [32]
activation: tanh
head_penalty: 0.0
linear_skip: false             # linear feedback path obs @ W(context) into the action

# Shared encoder + per-task linear heads w_i with the Omega(w_i) = ||w_i||^2 penalty (section 4).
encoder: [32]
context: none
context_dim: 4
context_hidden: []
head: multihead
head_hidden: []
activation: tanh
head_penalty: 1.0e-4
linear_skip: false             # linear feedback path obs @ W(context) into the action

# Descriptor-conditioned MLP for the MJX families: the normalized physical parameters (and the
# goal) through a small MLP, concatenated to the observation, two tanh layers of 64.
encoder: []
context: descriptor
context_dim: 16
context_hidden: [32]
head: concat
head_hidden: [64, 64]
activation: tanh
head_penalty: 0.0

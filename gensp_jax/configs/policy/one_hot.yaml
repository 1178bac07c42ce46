encoder: []
context: one_hot
context_dim: 4
context_hidden: []
head: concat
head_hidden: [32]
activation: tanh
head_penalty: 0.0
linear_skip: false             # linear feedback path obs @ W(context) into the action

# The lab's generalist: task-id embedding (dim 4) concatenated to x, one tanh layer of 32, plus a
# linear feedback path u += x @ (W_0 + D z) (zero at init). The lab's tasks have linear optimal
# laws u = -K_i x whose gains differ by task (of either sign when a or b do): the skip represents
# each exactly, where the tanh layer alone misses the bar on much of the family space
# (docs/results.md, "Defaults across the family space").
encoder: []
context: task_id
context_dim: 4
context_hidden: []
head: concat
head_hidden: [32]
activation: tanh
head_penalty: 0.0
linear_skip: true              # linear feedback path obs @ W(context) into the action

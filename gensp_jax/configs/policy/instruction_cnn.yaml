# Instruction-conditioned generalist that sees a depth image (family reacher_depth, 16x16x1):
# f_phi is a conv stack over the image part of the observation (where the family's obs_layout
# puts it), flattened and concatenated with the rest of the observation (joints), then an MLP
# of cnn_dense. SAME padding: 16x16 -> 8x8x8 -> 4x4x16 = 256 conv features.
# The context is the task's instruction (family.instructions, tasks/instructions.py), its token ids
# embedded (the vocabulary's size is the family's) and averaged over the non-padding words.
encoder: cnn                   # "cnn", or a list of MLP widths over the flat observation
cnn_channels: [8, 16]          # output channels of each convolution
cnn_kernels: [3, 3]            # square kernel size of each convolution
cnn_strides: [2, 2]            # stride of each convolution
cnn_dense: [64]                # MLP widths on [conv features, rest of the observation]
context: instruction           # each task's sentence: word embeddings mean-pooled, then an MLP
context_dim: 16
context_hidden: [32]
head: concat
head_hidden: [64]
activation: relu
head_penalty: 0.0
linear_skip: false             # linear feedback path obs @ W(context) into the action

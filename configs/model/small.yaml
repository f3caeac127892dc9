# CPU preset: fewer layers, an 8 x 8 field and half the width; same blocks as the paper.
num_layers: 4
grid_size: 8
channels: 64
num_heads: 4
num_patches: 4
encoder_depths: [1, 1]
bottleneck_depth: 1
window_size: 4
mlp_ratio: 2.0
msffn_kernels: [3, 5]
msffn_expansion: 2.0
msffn_recursions: 3
resblocks: 2

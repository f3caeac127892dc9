# Smallest sensible SC-Net: two layers, 32 channels. For tests and quick experiments.
num_layers: 2
grid_size: 8
channels: 32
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

# SC-Net as published (AAAI 2026, Implement Details): L=6, K=16, C=128, 4 heads, P=16.
num_layers: 6
grid_size: 16
channels: 128
num_heads: 4
num_patches: 16
encoder_depths: [2, 2]
bottleneck_depth: 2
window_size: 4
mlp_ratio: 2.0
msffn_kernels: [3, 5]
msffn_expansion: 2.0
msffn_recursions: 3
resblocks: 2

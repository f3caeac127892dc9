# A seconds-long run for tests and smoke checks: a 2-layer, 32-channel SC-Net on a few tiny
# synthetic pairs. Not meant to learn anything.
model:
  num_layers: 2
  grid_size: 8
  channels: 32
  num_heads: 4
  num_patches: 4
  encoder_depths: [1, 1]
  bottleneck_depth: 1
data:
  train: synthetic
  val: synthetic
  max_correspondences: 48
  synthetic:
    train_pairs: 8
    val_pairs: 4
    pairs:
      num_correspondences: [32, 64]
batch_size: 2
val_batch_size: 4
steps: 4
val_interval: 2
keep_checkpoints: 2
seed: 0
num_threads: 1
device: cpu

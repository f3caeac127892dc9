# A stage-2 candidate (measured, not shipped: README, model card): continue from stage 1
# (configs/train/small_synthetic.yaml) on the same kind of generated pairs, half of them
# normalized with COLMAP's focal guess (1.2 x the longer image side) instead of the true focal
# length: what verify sees for photos without EXIF (every scene of the README's benchmarks).
# 31 minutes on two CPU threads.
#   nice -n 10 python pipelines/train_small.py OUTPUT_DIR configs/train/small_synthetic.yaml \
#       configs/train/small_unknown_focal.yaml --install PATH.safetensors
model: small
# The staged pipeline replaces this with stage 1's weights.
init_weights: scnet_sfm/model/weights/scnet-small.safetensors
data:
  train: synthetic
  val: synthetic
  max_correspondences: 1000
  synthetic:
    train_pairs: 12000
    val_pairs: 256
    pairs:
      num_correspondences: [200, 2000]
      inlier_ratio: [0.05, 0.6]
      field_of_view: [0.3, 1.0]
      noise_px: [0.5, 2.0]
      near_epipolar_fraction: [0.0, 0.3]
      repeated_texture_fraction: [0.0, 0.3]
      clustered_fraction: [0.0, 0.3]
      unknown_focal_fraction: 0.5
batch_size: 8
val_batch_size: 16
steps: 3000
lr: 1.0e-4
lr_schedule: linear
lr_final: 4.0e-6
lr_decay_fraction: 1.0
# The initial weights already trained with lambda 0.5: keep it on from the first step.
regression_start_fraction: 0.0
val_interval: 500
keep_checkpoints: 6
seed: 2
num_threads: 2
device: auto

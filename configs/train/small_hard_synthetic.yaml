# A stage-2 candidate (measured, not shipped: README, model card): continue from stage 1
# (configs/train/small_synthetic.yaml) on harder generated pairs, closer to mutual-nearest-
# neighbour SIFT matching of large images: up to 4000 correspondences with as few as 2 %
# inliers (stage 1: 200-2000, from 5 %). About 70 minutes on two CPU threads (0.9 s a step).
#   nice -n 10 python pipelines/train_small.py OUTPUT_DIR configs/train/small_synthetic.yaml \
#       configs/train/small_hard_synthetic.yaml
model: small
init_weights: scnet_sfm/model/weights/scnet-small.safetensors
data:
  train: synthetic
  val: synthetic
  max_correspondences: 2000   # the paper's training cap
  synthetic:
    train_pairs: 16000
    val_pairs: 256
    pairs:
      num_correspondences: [500, 4000]
      inlier_ratio: [0.02, 0.6]
      field_of_view: [0.3, 1.0]
      noise_px: [0.5, 2.0]
      near_epipolar_fraction: [0.0, 0.3]
      repeated_texture_fraction: [0.0, 0.3]
      clustered_fraction: [0.0, 0.3]
batch_size: 8
val_batch_size: 16
steps: 4500
lr: 1.0e-4
lr_schedule: linear
lr_final: 4.0e-6
lr_decay_fraction: 1.0
# The initial weights already trained with lambda 0.5: keep it on from the first step.
regression_start_fraction: 0.0
val_interval: 500
keep_checkpoints: 9
seed: 1
num_threads: 2
device: auto

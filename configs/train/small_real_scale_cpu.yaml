# Issue 16's real-scale training on a CPU: the shipped small weights fine-tuned on generated
# pairs at the scale verify sees (N 1,500-8,000, cut to 4,000 per training pair, inlier ratios
# down to 2 %, a quarter normalized with COLMAP's focal guess), at half the shipped run's rate
# so that it stays near what carries over to internet photos. About 2.4 s a step on one thread.
#   nice -n 10 scnet-sfm train configs/train/small_real_scale_cpu.yaml OUTPUT_DIR [--resume]
model: small
init_weights: scnet_sfm/model/weights/scnet-small.safetensors
data:
  train: synthetic
  val: synthetic
  max_correspondences: 4000
  synthetic:
    train_pairs: 6400
    val_pairs: 128
    pairs:
      num_correspondences: [1500, 8000]
      inlier_ratio: [0.02, 0.6]
      field_of_view: [0.3, 1.0]
      max_rotation_deg: 45.0
      image_size_px: [1000.0, 2000.0]
      noise_px: [0.5, 2.0]
      near_epipolar_fraction: [0.0, 0.3]
      repeated_texture_fraction: [0.0, 0.3]
      clustered_fraction: [0.0, 0.3]
      unknown_focal_fraction: 0.25
batch_size: 4
val_batch_size: 8
steps: 1600
lr: 5.0e-5
lr_schedule: step   # ConvMatch's halving at 80 % of the run (docs/experiments.md)
lr_decay_factor: 0.5
lr_decay_fraction: 0.8
regression_start_fraction: 0.0   # fine-tuning: the regression term is on from the start
val_interval: 400
keep_checkpoints: 4
seed: 3
num_threads: 1
device: auto

# The shipped scnet-small weights: the small preset on generated pairs, about 40 minutes on one
# CPU thread (3000 steps at about 0.8 s, batch 8, N <= 1000, plus 12 validations of 256 pairs).
# Stage-2 candidates that continue from it: small_unknown_focal.yaml, small_hard_synthetic.yaml.
#   nice -n 10 python pipelines/train_small.py OUTPUT_DIR configs/train/small_synthetic.yaml \
#       [STAGE_2.yaml ...] --install PATH.safetensors
model: small
data:
  train: synthetic
  val: synthetic
  # Training pairs are cut to 1000 correspondences for CPU speed (the paper's cap is 2000);
  # validation scores every correspondence of pairs with up to 2000.
  max_correspondences: 1000
  synthetic:
    train_pairs: 12000   # two epochs of 3000 x 8
    val_pairs: 256
    pairs:
      num_correspondences: [200, 2000]
      inlier_ratio: [0.05, 0.6]
      field_of_view: [0.3, 1.0]
      noise_px: [0.5, 2.0]
      near_epipolar_fraction: [0.0, 0.3]
      repeated_texture_fraction: [0.0, 0.3]
      clustered_fraction: [0.0, 0.3]
batch_size: 8
val_batch_size: 16
steps: 3000
lr: 1.0e-4
lr_schedule: linear
lr_final: 4.0e-6
# The paper decays over its first 16% (80k of 500k steps), then trains 420k more steps at
# 4e-6. A 3000-step run is ~1% of the paper's samples and far from converged: decaying over
# 16% of it would leave 2500 steps at a rate too small to learn, so it decays over the whole run.
lr_decay_fraction: 1.0
regression_start_fraction: 0.04   # lambda 0 -> 0.5 at step 120, as 20k of 500k
val_interval: 250
keep_checkpoints: 2
seed: 0
num_threads: 1
device: auto

# Fine-tune the shipped scnet-small weights on real SIFT matches labelled by COLMAP models:
#   nice -n 10 python pipelines/finetune_real.py configs/train/finetune_real.yaml \
#       --out outputs/finetune_real --sacre-coeur DATA/sacre_coeur/images \
#       --phototourism DATA/photos/phototourism/images --freiburg DATA/photos/freiburg/images
# The pipeline sets data.train (its mix of real and generated pairs) and data.val (the
# held-apart real scene); run alone with scnet-sfm train, this fine-tunes on generated pairs.
model: small
init_weights: scnet_sfm/model/weights/scnet-small.safetensors
data:
  train: synthetic
  val: synthetic
  max_correspondences: 1000
  synthetic:
    # Generated pairs mixed into the pipeline's training file (same generator as the shipped
    # weights, another seed), so that the few real pairs do not make the run forget them.
    train_pairs: 1000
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
# About 20 minutes on two CPU threads (about 0.7 s a step, plus four validations).
steps: 1600
lr: 1.0e-4
lr_schedule: linear
lr_final: 4.0e-6
lr_decay_fraction: 1.0
# The initial weights already trained with lambda 0.5: keep it on from the first step.
regression_start_fraction: 0.0
val_interval: 400
keep_checkpoints: 2
seed: 0
num_threads: 2
device: auto

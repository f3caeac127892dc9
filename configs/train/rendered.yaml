# Stage 2 after configs/train/small_synthetic.yaml: fine-tune the shipped weights (pre-trained on
# generated pairs) on rendered scenes with real SIFT matching (measured in the README's model
# card; not shipped, as it lost to the shipped weights on Strecha with mutual-NN matches):
#   nice -n 5 python pipelines/train_rendered.py configs/train/rendered.yaml \
#       --out outputs/train_rendered --textures PHOTOS_DIR [--textures ...] \
#       --install scnet_sfm/model/weights/scnet-small.safetensors
# The pipeline renders data.train / data.val (configs/data/rendered.yaml) before training; run
# alone with scnet-sfm train, point them at pairs files made by `scnet-sfm dataset render`.
model: small
init_weights: scnet_sfm/model/weights/scnet-small.safetensors
data:
  train: outputs/rendered/train.h5
  val: outputs/rendered/val.h5
  max_correspondences: 1000
  synthetic:
    # The generated pairs the pipeline mixes in (--synthetic-pairs; the pre-training ranges).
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
# 45 min on two CPU threads (about 0.6 s a step, plus 8 validations of 325 pairs).
steps: 4000
# Twice the pre-training rate: the new data should move the weights within one short run.
lr: 2.0e-4
lr_schedule: linear
lr_final: 4.0e-6
lr_decay_fraction: 1.0
# The initial weights already trained with lambda 0.5: keep it on from the first step.
regression_start_fraction: 0.0
val_interval: 500
keep_checkpoints: 2
seed: 0
num_threads: 2
device: auto

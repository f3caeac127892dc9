# Default verification: SC-Net prunes, pycolmap's RANSAC decides on what is kept, the model's
# explained matches are collected back (see README, "Inlier modes").
weights: null            # null: the weights shipped with the package
device: auto
batch_size: 16
mode: hybrid
prune_threshold: -2.0
# Reject a geometry that random matches would reach with this probability (1.0: off, as COLMAP).
max_chance_probability: 1.0e-10
geometry:
  min_num_inliers: 15    # COLMAP's default
  max_error_px: 4.0      # COLMAP's default RANSAC threshold
  confidence: 0.999
  max_num_trials: 10000
  random_seed: 0

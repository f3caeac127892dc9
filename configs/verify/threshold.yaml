# The paper's rule: inliers are the matches with logit > 0; pycolmap estimates E/F/H on them.
weights: null
device: auto
batch_size: 16
mode: threshold
logit_threshold: 0.0
geometry:
  min_num_inliers: 15
  max_error_px: 4.0

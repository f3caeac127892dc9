# The paper's rule: inliers are the matches with logit > 0; pycolmap estimates E/F/H on them.
weights: null
device: auto
batch_size: 16
mode: threshold
logit_threshold: 0.0
max_chance_probability: 1.0e-10  # reject what random matches explain (1.0: off)
geometry:
  min_num_inliers: 15
  max_error_px: 4.0

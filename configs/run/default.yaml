# `scnet-sfm run` with COLMAP's usual choices: exhaustive SIFT matching with the ratio test,
# SC-Net verification (hybrid mode), incremental mapping. Unordered photo collections.
extraction:
  camera_model: SIMPLE_RADIAL
  single_camera: false
  max_image_size: 3200
  max_num_features: 8192
matching:
  method: exhaustive
  mutual_nn: false
  max_ratio: 0.8
verify:
  mode: hybrid
  geometry:
    min_num_inliers: 15
    max_error_px: 4.0
reconstruct:
  mapper: incremental

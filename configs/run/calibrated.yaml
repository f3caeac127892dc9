# One calibrated camera with known intrinsics that stay fixed during mapping. Replace the
# parameters with your calibration (PINHOLE: fx, fy, cx, cy) or pass --camera-params.
extraction:
  camera_model: PINHOLE
  single_camera: true
  camera_params: [1000.0, 1000.0, 960.0, 540.0]
matching:
  method: exhaustive
  mutual_nn: true
reconstruct:
  refine_intrinsics: false

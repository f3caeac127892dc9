# Rendered training pairs (scnet_sfm/data/rendered.py, RenderOptions): real photo textures on
# planes and boxes, pycolmap SIFT matching, labels from the known geometry.
#   scnet-sfm dataset render outputs/rendered/train.h5 --config configs/data/rendered.yaml \
#       --scenes 2000 --workers 2 --textures PHOTOS_DIR [--textures ...]
# Textures: the photos inside scikit-image plus every folder given (texture_dirs or --textures).
package_textures: true
texture_dirs: []
texture_max_side: 1024
image_size: [640, 480]
views_per_scene: 3               # every pair of a scene's views is matched: 3 pairs
horizontal_fov_deg: [40.0, 80.0]
zoom_change_probability: 0.3
num_boxes: [0, 4]
num_panels: [0, 3]
ground_probability: 0.6
repeated_texture_probability: 0.3   # tiled crops: facades, tiles, fences
repeat_tiles: [3, 10]
motion_weights: [0.5, 0.2, 0.3]     # orbit (wide baseline), forward, lateral
max_orbit_deg: 45.0
max_roll_deg: 20.0
large_roll_probability: 0.1
exposure: [0.6, 1.4]
gamma: [0.7, 1.4]
blur_sigma_px: [0.0, 1.5]
noise_std: [0.0, 6.0]
max_num_features: 4096
mutual_nn_fraction: 0.5          # the rest: COLMAP's ratio test (0.8)
unknown_focal_fraction: 0.25     # inputs normalized with COLMAP's focal guess, as verify must
max_transfer_px: 4.0
min_matches: 16

# Video frames or an ordered walk-through: one camera, each frame matched with its 10 next
# frames (and 2, 4, 8, ... frames ahead), loose matching for SC-Net to prune.
extraction:
  single_camera: true
matching:
  method: sequential
  overlap: 10
  quadratic_overlap: true
  mutual_nn: true
reconstruct:
  mapper: incremental

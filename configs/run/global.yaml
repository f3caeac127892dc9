# pycolmap's global mapper (GLOMAP): all images at once, faster than incremental mapping on
# large collections. It relies on good focal lengths: prefer images with EXIF data or pass
# known intrinsics (--camera-params).
matching:
  method: exhaustive
  mutual_nn: true
reconstruct:
  mapper: global

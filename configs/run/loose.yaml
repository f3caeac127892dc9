# Looser matching that SC-Net makes safe: mutual nearest neighbours without Lowe's ratio test.
# More putative matches, and many more outliers, which SC-Net prunes before RANSAC. Helps on
# repetitive or weakly textured scenes where the ratio test discards true matches.
matching:
  method: exhaustive
  mutual_nn: true
verify:
  mode: hybrid
reconstruct:
  mapper: incremental

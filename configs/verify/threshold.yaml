# The paper's rule: inliers are the matches with logit > logit_threshold; pycolmap estimates the
# geometry on those alone.
# Use: scnet-sfm verify database.db --config threshold
mode: threshold
# Every pair through the network: the cascade would decide the easy ones by their model.
cascade: false
logit_threshold: 0.0

# The default rule (VerifyOptions' defaults): SC-Net prunes at logit > prune_threshold and ranks
# all matches for PROSAC; pycolmap's estimator decides; chance-consensus test on.
# Use: scnet-sfm verify database.db --config hybrid [--set key=value ...]
mode: hybrid

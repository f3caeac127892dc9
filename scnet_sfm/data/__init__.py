"""Training and test data for SC-Net."""

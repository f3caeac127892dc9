"""scnet-sfm: SC-Net learned outlier rejection for COLMAP."""

__version__ = "0.1.0"

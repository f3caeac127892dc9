"""SC-Net model, loss and weights."""

from .scnet import PRESETS, SCNet, SCNetConfig, weighted_eight_point

__all__ = ["PRESETS", "SCNet", "SCNetConfig", "weighted_eight_point"]

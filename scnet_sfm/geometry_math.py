"""Plain numpy two-view geometry (no pycolmap): rotations and essential matrices.

Epipolar errors live in :mod:`scnet_sfm.geometry` (one implementation for labels and metrics).
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """[3] -> [3, 3] cross-product matrix."""
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=float)


def rotation_from_axis_angle(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, [3] -> [3, 3]."""
    angle = np.linalg.norm(rotvec)
    if angle < 1e-12:
        return np.eye(3)
    k = skew(rotvec / angle)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def essential_from_pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """E = [t]x R for x2 = R x1 + t, unit Frobenius norm."""
    essential = skew(translation) @ rotation
    return essential / np.linalg.norm(essential)

"""Plain numpy two-view geometry (no pycolmap): rotations and essential matrices.

Epipolar errors live in :mod:`scnet_sfm.geometry` (one implementation for labels and metrics).
"""

from __future__ import annotations

import numpy as np

# COLMAP's focal length for an image without EXIF: this factor times its longer side.
COLMAP_FOCAL_GUESS = 1.2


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


def essential_in_intrinsics(
    essential: np.ndarray,
    true1: np.ndarray,
    true2: np.ndarray,
    used1: np.ndarray,
    used2: np.ndarray,
) -> np.ndarray:
    """The epipolar matrix in the coordinates normalized by ``used`` intrinsics (e.g. COLMAP's
    focal guess) of an essential matrix in those of the ``true`` ones; unit Frobenius norm.

    x_true = K_true^-1 K_used x_used, so x2_used^T (K_true2^-1 K_used2)^T E (K_true1^-1 K_used1)
    x1_used = 0: the matrix an 8-point estimate sees in the coordinates the network gets.
    """
    matrix = (np.linalg.inv(true2) @ used2).T @ essential @ (np.linalg.inv(true1) @ used1)
    return matrix / np.linalg.norm(matrix)

"""Plain numpy two-view geometry (no pycolmap): rotations, essential matrices, epipolar errors."""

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


def symmetric_epipolar_distance(
    essential: np.ndarray, x1: np.ndarray, x2: np.ndarray
) -> np.ndarray:
    """Squared symmetric epipolar distance (OANet's labels, threshold 1e-4). x1, x2 [N, 2]."""
    h1 = np.hstack([x1, np.ones((len(x1), 1))])
    h2 = np.hstack([x2, np.ones((len(x2), 1))])
    lines2 = h1 @ essential.T
    lines1 = h2 @ essential
    residual = np.sum(h2 * lines2, axis=1) ** 2
    with np.errstate(divide="ignore"):
        return residual * (
            1 / np.maximum(np.sum(lines2[:, :2] ** 2, axis=1), 1e-15)
            + 1 / np.maximum(np.sum(lines1[:, :2] ** 2, axis=1), 1e-15)
        )

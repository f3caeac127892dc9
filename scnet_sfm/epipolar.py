"""Plain numpy two-view geometry (no pycolmap): rotations, essential matrices, epipolar
distances, relative poses and their errors. One implementation each, for labels, losses'
ground truth and metrics alike."""

from __future__ import annotations

import math

import numpy as np

from .errors import GeometryError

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


def relative_pose(
    rotation1: np.ndarray, translation1: np.ndarray, rotation2: np.ndarray, translation2
) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of cam2_from_cam1 (x2 = R x1 + t) from two world-to-camera poses."""
    rotation = np.asarray(rotation2) @ np.asarray(rotation1).T
    return rotation, np.asarray(translation2) - rotation @ np.asarray(translation1)


def relative_pose_errors(
    rotation: np.ndarray, translation: np.ndarray, true_rotation: np.ndarray, true_translation
) -> tuple[float, float]:
    """(rotation error, translation direction error) in degrees; see the module docstring.

    Both angles go through atan2 (sine and cosine parts), which stays exact near 0 where
    arccos loses half the digits.
    """
    difference = np.asarray(rotation, dtype=np.float64).T @ np.asarray(true_rotation)
    sine = np.linalg.norm(difference - difference.T) / (2 * math.sqrt(2))
    cosine = (np.trace(difference) - 1) / 2
    t = np.asarray(translation, dtype=np.float64).ravel()
    t_true = np.asarray(true_translation, dtype=np.float64).ravel()
    translation_error = math.atan2(np.linalg.norm(np.cross(t, t_true)), abs(t @ t_true))
    return math.degrees(math.atan2(sine, cosine)), math.degrees(translation_error)


def sampson_error(matrix: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Squared Sampson distance of correspondences to an essential or fundamental matrix.

    Args:
        matrix: (3, 3) E (with normalized x1, x2) or F (with pixel x1, x2), x2^T M x1 = 0.
        x1: (N, 2) points in the first image.
        x2: (N, 2) points in the second image.

    Returns:
        (N,) float64 squared distances, in the units of the points squared.
    """
    line2, line1, residual = _epipolar_terms(matrix, x1, x2)
    denominator = line2[:, 0] ** 2 + line2[:, 1] ** 2 + line1[:, 0] ** 2 + line1[:, 1] ** 2
    return residual**2 / denominator


def symmetric_epipolar_distance(matrix: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Squared symmetric epipolar distance, as OANet/SC-Net compute their labels.

    A correspondence is a ground-truth inlier when this is below 1e-4 with E and normalized
    coordinates. The small constant keeps points on an epipole finite, as in OANet.

    Args:
        matrix: (3, 3) E or F with x2^T M x1 = 0.
        x1: (N, 2) points in the first image.
        x2: (N, 2) points in the second image.

    Returns:
        (N,) float64: residual^2 * (1 / |l2|^2 + 1 / |l1|^2), l2 = M x1 and l1 = M^T x2
        restricted to their first two components.
    """
    line2, line1, residual = _epipolar_terms(matrix, x1, x2)
    inverse2 = 1.0 / (line2[:, 0] ** 2 + line2[:, 1] ** 2 + 1e-15)
    inverse1 = 1.0 / (line1[:, 0] ** 2 + line1[:, 1] ** 2 + 1e-15)
    return residual**2 * (inverse2 + inverse1)


def _epipolar_terms(
    matrix: np.ndarray, x1: np.ndarray, x2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Epipolar lines M x1 (N, 3) in image 2, M^T x2 (N, 3) in image 1, residuals (N,)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (3, 3):
        raise GeometryError(f"expected a (3, 3) matrix, got shape {matrix.shape}")
    x1 = as_points(x1, "x1")
    x2 = as_points(x2, "x2")
    if len(x1) != len(x2):
        raise GeometryError(f"x1 and x2 must have as many rows, got {len(x1)} and {len(x2)}")
    homogeneous1 = np.column_stack([x1, np.ones(len(x1))])
    homogeneous2 = np.column_stack([x2, np.ones(len(x2))])
    line2 = homogeneous1 @ matrix.T
    line1 = homogeneous2 @ matrix
    residual = np.sum(homogeneous2 * line2, axis=1)
    return line2, line1, residual


def as_points(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise GeometryError(f"{name} must have shape (N, 2), got {points.shape}")
    return np.ascontiguousarray(points)

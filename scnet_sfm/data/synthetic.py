"""Geometric synthetic two-view correspondences: cheap, unlimited, with exact labels.

Random calibrated cameras looking at random 3D points; inliers are noisy projections, outliers
are drawn uniformly over the second image's field of view. Used for pre-training and tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry_math import (
    essential_from_pose,
    rotation_from_axis_angle,
    symmetric_epipolar_distance,
)


@dataclass(frozen=True)
class SyntheticPairOptions:
    """Ranges of the random two-view scenes.

    Attributes:
        num_correspondences: N per pair.
        inlier_ratio: (min, max) fraction of true correspondences.
        max_rotation_deg: largest relative rotation.
        depth: (min, max) scene depth in units of the baseline.
        field_of_view: half-width of the normalized image plane (tan of half the FOV).
        noise: keypoint noise std in normalized units (1 px at f = 1000 is 1e-3).
    """

    num_correspondences: int = 1000
    inlier_ratio: tuple[float, float] = (0.1, 0.6)
    max_rotation_deg: float = 30.0
    depth: tuple[float, float] = (2.0, 12.0)
    field_of_view: float = 0.6
    noise: float = 1e-3


@dataclass(frozen=True)
class SyntheticPair:
    """corr [N, 4] float32 (x1, y1, x2, y2), distances [N] squared symmetric epipolar distance
    under the true geometry, E [3, 3], R [3, 3], t [3] (x2 = R x1 + t, unit t)."""

    corr: np.ndarray
    distances: np.ndarray
    E: np.ndarray
    R: np.ndarray
    t: np.ndarray


def random_pair(rng: np.random.Generator, options: SyntheticPairOptions) -> SyntheticPair:
    """One random two-view problem."""
    n = options.num_correspondences
    axis = rng.normal(size=3)
    angle = np.deg2rad(rng.uniform(0, options.max_rotation_deg))
    rotation = rotation_from_axis_angle(axis / np.linalg.norm(axis) * angle)
    translation = rng.normal(size=3)
    translation /= np.linalg.norm(translation)

    num_inliers = round(n * rng.uniform(*options.inlier_ratio))
    x1 = np.empty((0, 2))
    x2 = np.empty((0, 2))
    while len(x1) < num_inliers:  # rejection-sample points visible in both views
        count = 4 * num_inliers
        image1 = rng.uniform(-options.field_of_view, options.field_of_view, size=(count, 2))
        depth = rng.uniform(*options.depth, size=(count, 1))
        points = np.hstack([image1, np.ones((count, 1))]) * depth
        points2 = points @ rotation.T + translation
        visible = points2[:, 2] > 0.1
        image2 = points2[visible, :2] / points2[visible, 2:]
        inside = np.all(np.abs(image2) < options.field_of_view, axis=1)
        x1 = np.vstack([x1, image1[visible][inside]])
        x2 = np.vstack([x2, image2[inside]])
    x1, x2 = x1[:num_inliers], x2[:num_inliers]
    x1 = x1 + rng.normal(scale=options.noise, size=x1.shape)
    x2 = x2 + rng.normal(scale=options.noise, size=x2.shape)

    fov = options.field_of_view
    outliers1 = rng.uniform(-fov, fov, size=(n - num_inliers, 2))
    outliers2 = rng.uniform(-fov, fov, size=(n - num_inliers, 2))
    corr = np.vstack([np.hstack([x1, x2]), np.hstack([outliers1, outliers2])])
    corr = corr[rng.permutation(n)]
    essential = essential_from_pose(rotation, translation)
    distances = symmetric_epipolar_distance(essential, corr[:, :2], corr[:, 2:])
    return SyntheticPair(
        corr.astype(np.float32), distances.astype(np.float32), essential, rotation, translation
    )


def random_batch(rng: np.random.Generator, batch: int, options: SyntheticPairOptions):
    """Stacked arrays of ``batch`` pairs: corr [B, N, 4], distances [B, N], E [B, 3, 3]."""
    pairs = [random_pair(rng, options) for _ in range(batch)]
    return (
        np.stack([p.corr for p in pairs]),
        np.stack([p.distances for p in pairs]),
        np.stack([p.E for p in pairs]).astype(np.float32),
    )

"""Shared fixtures: small synthetic COLMAP databases made with pycolmap's synthesizer."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import pytest


@dataclass(frozen=True)
class SyntheticScene:
    """A raw-match COLMAP database and the truth it was made from.

    Attributes:
        database_path: database with cameras, images, keypoints and matches; no geometries.
        reconstruction: the true cameras, poses and 3D points.
        true_inliers: pair id -> (I, 2) uint32 matches that are projections of one 3D point.
    """

    database_path: Path
    reconstruction: pycolmap.Reconstruction
    true_inliers: dict[int, np.ndarray]


def make_synthetic_database(
    path: Path,
    *,
    num_cameras: int = 2,
    images_per_camera: int = 3,
    num_points3D: int = 300,
    inlier_match_ratio: float = 0.7,
    prior_focal_length: bool = True,
    noise_px: float = 0.5,
    seed: int = 0,
) -> SyntheticScene:
    """Write a synthetic database of exhaustive matches to ``path`` and return it with its truth.

    The true two-view geometries that pycolmap writes are read as the true inlier sets and then
    cleared, so the database looks like COLMAP's after matching without verification.
    """
    pycolmap.set_random_seed(seed)  # the synthesizer draws from pycolmap's global generator
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = num_cameras
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = images_per_camera
    options.num_points3D = num_points3D
    options.inlier_match_ratio = inlier_match_ratio
    options.camera_has_prior_focal_length = prior_focal_length
    options.match_config = pycolmap.SyntheticDatasetMatchConfig.EXHAUSTIVE
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = noise_px
    with pycolmap.Database.open(path) as database:
        reconstruction = pycolmap.synthesize_dataset(options, database)
        pycolmap.synthesize_noise(noise, reconstruction, database)
        pair_ids, geometries = database.read_two_view_geometries()
        true_inliers = {
            pair_id: np.array(geometry.inlier_matches, dtype=np.uint32)
            for pair_id, geometry in zip(pair_ids, geometries, strict=True)
        }
        database.clear_two_view_geometries()
    return SyntheticScene(path, reconstruction, true_inliers)


@pytest.fixture
def make_scene(tmp_path: Path) -> Callable[..., SyntheticScene]:
    """Factory: ``make_scene(name="database.db", **make_synthetic_database_kwargs)``."""

    def make(name: str = "database.db", **kwargs: object) -> SyntheticScene:
        return make_synthetic_database(tmp_path / name, **kwargs)

    return make


@pytest.fixture
def synthetic_scene(make_scene: Callable[..., SyntheticScene]) -> SyntheticScene:
    """Six images (two cameras with prior focal lengths), 300 points, 70 % inlier matches."""
    return make_scene()

"""COLMAP sparse models (a reconstruction folder such as sparse/0): reading one, and the
relative pose of two of its poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from ..epipolar import relative_pose
from ..errors import DatabaseError


def read_model(path: str | Path) -> pycolmap.Reconstruction:
    """The reconstruction in a sparse model folder (binary or text), or one DatabaseError that
    says what is missing."""
    path = Path(path)
    if not path.is_dir():
        raise DatabaseError(f"sparse model folder not found: {path} (pass e.g. sparse/0)")
    try:
        return pycolmap.Reconstruction(path)
    except (RuntimeError, ValueError) as error:
        raise DatabaseError(
            f"{path} holds no readable COLMAP model (need cameras, images, points3D .bin or "
            f".txt): {error}"
        ) from error


def cam2_from_cam1(
    cam1_from_world: pycolmap.Rigid3d, cam2_from_world: pycolmap.Rigid3d
) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of cam2_from_cam1 (x2 = R x1 + t) from two pycolmap world-to-camera poses."""
    return relative_pose(
        cam1_from_world.rotation.matrix(),
        cam1_from_world.translation,
        cam2_from_world.rotation.matrix(),
        cam2_from_world.translation,
    )

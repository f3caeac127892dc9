"""The verifiers scnet-sfm is measured against, behind one interface."""

from __future__ import annotations

import os
from pathlib import Path

import pycolmap


def colmap_verification(
    path: str | os.PathLike[str],
    two_view_options: pycolmap.TwoViewGeometryOptions,
    num_threads: int,
) -> None:
    """COLMAP's own geometric verification of every matched pair of ``path``, in place: the
    baseline scnet-sfm is measured against (``GeometryOptions.to_pycolmap()`` gives the same
    estimation options ``verify`` uses)."""
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = num_threads
    pycolmap.geometric_verification(
        Path(path), verifier_options=verifier, two_view_geometry_options=two_view_options
    )

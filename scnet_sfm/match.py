"""Stage 2: raw SIFT matches of the planned image pairs (pycolmap), without verification.

``match_features(database)`` matches only the pairs pycolmap's pair generator plans that have no
matches row yet. It never runs COLMAP's geometric verification: ``verify`` does that.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from . import colmap
from .device import check_device_name
from .errors import ConfigError
from .stages import check_positive, colmap_errors, note, pycolmap_device, quiet_colmap

MATCHERS = ("exhaustive", "sequential")
_MATCH_FUNCTIONS = {
    "exhaustive": pycolmap.match_exhaustive,
    "sequential": pycolmap.match_sequential,
}


@dataclass(frozen=True)
class MatchingOptions:
    """SIFT matching options (COLMAP's defaults unless noted).

    Attributes:
        method: exhaustive (every pair) or sequential (neighbours in name order, for videos).
        mutual_nn: mutual nearest neighbours without Lowe's ratio test. COLMAP needs the ratio
            test to keep outliers down; SC-Net removes them, so the looser matching can keep more
            true matches (repetitive or weakly textured scenes lose many to the ratio test).
        max_ratio: Lowe's ratio test threshold (ignored with ``mutual_nn``).
        max_num_matches: matches kept per pair.
        overlap: sequential: each image is matched with this many following images.
        quadratic_overlap: sequential: also match the images 2, 4, 8, ... ahead.
        device: auto (CUDA when pycolmap is built with it), cpu or cuda.
        num_threads: CPU threads; -1 uses all.
    """

    method: str = "exhaustive"
    mutual_nn: bool = False
    max_ratio: float = 0.8
    max_num_matches: int = 32768
    overlap: int = 10
    quadratic_overlap: bool = True
    device: str = "auto"
    num_threads: int = -1

    def __post_init__(self) -> None:
        if self.method not in MATCHERS:
            raise ConfigError(f"matching method must be one of {MATCHERS}, got {self.method!r}")
        if not 0 < self.max_ratio <= 1:
            raise ConfigError(f"max_ratio must be in (0, 1], got {self.max_ratio}")
        check_positive(self, "max_num_matches", "overlap")
        check_device_name(self.device)

    def matching_options(self) -> pycolmap.FeatureMatchingOptions:
        options = pycolmap.FeatureMatchingOptions()
        options.num_threads = self.num_threads
        options.max_num_matches = self.max_num_matches
        options.skip_geometric_verification = True  # SC-Net verifies
        options.sift.cross_check = True  # mutual nearest neighbours (COLMAP's default too)
        options.sift.max_ratio = 1.0 if self.mutual_nn else self.max_ratio
        return options

    def pairing_options(self) -> colmap.PairingOptions:
        if self.method == "exhaustive":
            return pycolmap.ExhaustivePairingOptions()
        options = pycolmap.SequentialPairingOptions()
        options.overlap = self.overlap
        options.quadratic_overlap = self.quadratic_overlap
        return options


@dataclass(frozen=True)
class MatchingReport:
    """What matching did: ``pairs`` planned by the pair generator, ``matched`` of them now."""

    method: str
    pairs: int
    matched: int

    def summary(self) -> str:
        done = self.pairs - self.matched
        return f"matching ({self.method}): {self.matched} pairs matched, {done} already done"


def clear_matches(database: str | Path) -> None:
    """Delete every raw match and two-view geometry, keeping images and keypoints (matching
    with other settings starts again from here)."""
    with colmap_errors("clearing matches"), pycolmap.Database.open(database) as db:
        db.clear_two_view_geometries()
        db.clear_matches()


def match_features(
    database: str | Path, options: MatchingOptions | None = None, *, progress: bool = True
) -> MatchingReport:
    """Match the pairs the chosen pairing plans that have no matches yet, without verification."""
    options = options or MatchingOptions()
    database = Path(database)
    pairing = options.pairing_options()
    with quiet_colmap(not progress):
        planned = colmap.planned_pair_ids(database, pairing)
    with colmap.open_read_only(database) as reader:
        missing = planned - reader.attempted_pair_ids()
    if missing:
        # pycolmap matches a pairing in one call, without a callback: lines instead of a bar.
        note(progress, f"matching {len(missing)} image pairs ({options.method})")
        start = time.perf_counter()
        with colmap_errors("feature matching"), quiet_colmap(not progress):
            _MATCH_FUNCTIONS[options.method](
                database,
                matching_options=options.matching_options(),
                pairing_options=pairing,
                device=pycolmap_device(options.device),
            )
        note(progress, f"matched {len(missing)} pairs in {time.perf_counter() - start:.1f} s")
    return MatchingReport(options.method, len(planned), len(missing))

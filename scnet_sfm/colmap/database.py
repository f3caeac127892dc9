"""``ColmapDatabase``: a COLMAP database read and written through pycolmap."""

from __future__ import annotations

import functools
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import DatabaseError
from .journal import PairVerdict, completed_pair_ids
from .validate import check_database

# TwoViewGeometry.config is a plain int; it compares equal to these enum members.
_CONFIG = pycolmap.TwoViewGeometryConfiguration
# Mappers ignore these configurations, so writing them would only hide a caller's bug.
_UNUSABLE_CONFIGS = (_CONFIG.UNDEFINED, _CONFIG.DEGENERATE)


@dataclass(frozen=True)
class ImagePair:
    """Raw (putative) matches of one image pair, in stored order (image_id1 < image_id2).

    Attributes:
        pair_id: COLMAP pair id of (image_id1, image_id2).
        image_id1: the smaller image id.
        image_id2: the larger image id.
        matches: (M, 2) uint32 keypoint indices into image_id1's and image_id2's keypoints.
    """

    pair_id: int
    image_id1: int
    image_id2: int
    matches: np.ndarray


# (image_id1, image_id2, geometry); None rejects the pair.
GeometryItem = tuple[int, int, pycolmap.TwoViewGeometry | None]


class ColmapDatabase:
    """A COLMAP database opened with pycolmap, read as numpy arrays, written in batches.

    Use as a context manager: ``with ColmapDatabase(path) as db: ...``. Entering runs
    ``check_database`` first, because ``pycolmap.Database.open`` would create a missing file
    and fails without a reason when another process holds the write lock. Opening migrates an
    old schema in place: open the copy you mean to change.

    Args:
        path: the database file.
        keypoint_cache_size: images whose keypoints stay in memory, least recently used
            dropped first (128 images of 8k SIFT keypoints take about 16 MB).
    """

    def __init__(self, path: str | os.PathLike[str], *, keypoint_cache_size: int = 128) -> None:
        if keypoint_cache_size < 1:
            raise DatabaseError(f"keypoint_cache_size must be >= 1, got {keypoint_cache_size}")
        self.path = Path(path)
        # Pairs share images: each image's keypoints are read once while it is in use.
        self._cached_keypoints = functools.lru_cache(maxsize=keypoint_cache_size)(
            self._read_keypoints
        )
        self._handle: pycolmap.Database | None = None
        self._cameras: dict[int, pycolmap.Camera] | None = None
        self._images: dict[int, pycolmap.Image] | None = None
        self._num_matches: dict[int, int] | None = None

    def __enter__(self) -> ColmapDatabase:
        check_database(self.path)
        try:
            self._handle = pycolmap.Database.open(self.path)
        except RuntimeError as error:
            raise DatabaseError(f"pycolmap cannot open {self.path}: {error}") from error
        return self

    def __exit__(self, *exc_info: object) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None

    @property
    def _database(self) -> pycolmap.Database:
        if self._handle is None:
            raise DatabaseError(f"{self.path} is not open; use `with ColmapDatabase(path) as db`")
        return self._handle

    # ------------------------------------------------------------------- reading

    def cameras(self) -> dict[int, pycolmap.Camera]:
        """All cameras by camera id."""
        if self._cameras is None:
            self._cameras = {cam.camera_id: cam for cam in self._database.read_all_cameras()}
        return self._cameras

    def images(self) -> dict[int, pycolmap.Image]:
        """All images by image id (name, camera_id; no pose: the database has none)."""
        if self._images is None:
            self._images = {image.image_id: image for image in self._database.read_all_images()}
        return self._images

    def camera_of(self, image_id: int) -> pycolmap.Camera:
        """The camera of an image."""
        image = self.images().get(image_id)
        if image is None:
            raise DatabaseError(f"{self.path} has no image with id {image_id}")
        return self.cameras()[image.camera_id]

    def keypoints(self, image_id: int) -> np.ndarray:
        """(K, 2) float64 read-only keypoint positions in pixels.

        COLMAP's convention: the centre of the top-left pixel is (0.5, 0.5). Only the first two
        stored columns are returned (the others hold the affine shape).
        """
        return self._cached_keypoints(image_id)

    def _read_keypoints(self, image_id: int) -> np.ndarray:
        points = np.array(self._database.read_keypoints(image_id)[:, :2], dtype=np.float64)
        points.setflags(write=False)  # shared through the cache
        return points

    def num_matches(self) -> dict[int, int]:
        """Raw match count by pair id, for every pair with at least one raw match."""
        if self._num_matches is None:
            pair_ids, counts = self._database.read_num_matches()
            self._num_matches = {
                pair_id: count for pair_id, count in zip(pair_ids, counts, strict=True) if count > 0
            }
        return self._num_matches

    def pair_ids(self) -> list[int]:
        """Ids of all pairs with raw matches, ascending (grouped by their first image)."""
        return sorted(self.num_matches())

    def raw_pairs(self) -> list[ImagePair]:
        """All pairs with raw matches, ascending pair id. Holds every match in memory: prefer
        ``iter_pairs`` on large databases."""
        return list(self.iter_pairs())

    def iter_pairs(self, pair_ids: Iterable[int] | None = None) -> Iterator[ImagePair]:
        """Read pairs one at a time (all pairs with raw matches by default), so that memory
        holds one pair's matches, not the whole table."""
        for pair_id in self.pair_ids() if pair_ids is None else pair_ids:
            image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
            matches = np.asarray(self._database.read_matches(image_id1, image_id2), np.uint32)
            yield ImagePair(pair_id, image_id1, image_id2, matches.reshape(-1, 2))

    def geometry(self, image_id1: int, image_id2: int) -> pycolmap.TwoViewGeometry | None:
        """The stored two-view geometry of a pair (seen from image_id1), None if it has none."""
        if not self._database.exists_two_view_geometry(image_id1, image_id2):
            return None
        return self._database.read_two_view_geometry(image_id1, image_id2)

    def verified_pair_ids(self) -> set[int]:
        """Ids of the pairs that have a geometry with at least one inlier match."""
        pair_ids, _ = self._database.read_two_view_geometry_num_inliers()
        return set(pair_ids)

    def completed_pair_ids(self) -> set[int]:
        """Journaled pairs that need no new verification (see ``journal.completed_pair_ids``)."""
        num_inliers = dict(zip(*self._database.read_two_view_geometry_num_inliers(), strict=True))
        return completed_pair_ids(self.path, self.num_matches(), num_inliers)

    # ------------------------------------------------------------------- writing

    def write_geometries(self, items: Sequence[GeometryItem]) -> list[PairVerdict]:
        """Write one batch of verdicts in one transaction; journal the result afterwards.

        Each item is (image_id1, image_id2, geometry): a geometry replaces the pair's stored
        one; None rejects the pair and deletes its stored geometry. Raw matches are untouched.
        Items are validated before anything is written. pycolmap's transaction commits even
        when a write fails midway; such a batch raises and is not journaled, so its pairs are
        verified again next time.

        Writing does not journal by itself (a baseline written by other means must not mark
        pairs as done): resume needs ``append_journal(db.path, db.write_geometries(items))``.

        Returns:
            The verdicts to journal, one per item.
        """
        verdicts = [self._verdict(*item) for item in items]
        database = self._database
        try:
            with pycolmap.DatabaseTransaction(database):
                for image_id1, image_id2, geometry in items:
                    _replace_geometry(database, image_id1, image_id2, geometry)
        except (RuntimeError, ValueError) as error:
            raise DatabaseError(f"writing geometries to {self.path} failed: {error}") from error
        return verdicts

    def _verdict(
        self, image_id1: int, image_id2: int, geometry: pycolmap.TwoViewGeometry | None
    ) -> PairVerdict:
        pair_id = pycolmap.image_pair_to_pair_id(image_id1, image_id2)
        num_matches = self.num_matches().get(pair_id, 0)
        if image_id1 == image_id2 or num_matches == 0:
            raise DatabaseError(
                f"pair ({image_id1}, {image_id2}) has no raw matches in {self.path}"
            )
        if geometry is None:
            return PairVerdict(pair_id, num_matches, 0)
        pair = f"pair ({image_id1}, {image_id2})"
        if geometry.config in _UNUSABLE_CONFIGS or len(geometry.inlier_matches) == 0:
            raise DatabaseError(
                f"{pair}: refusing to write a {_CONFIG(geometry.config).name} geometry with "
                f"{len(geometry.inlier_matches)} inliers; pass None to reject the pair"
            )
        if geometry.config == _CONFIG.CALIBRATED and not (
            self.camera_of(image_id1).has_prior_focal_length
            and self.camera_of(image_id2).has_prior_focal_length
        ):
            raise DatabaseError(
                f"{pair}: CALIBRATED needs both cameras to have a prior focal length; "
                "estimate it as UNCALIBRATED (with F)"
            )
        return PairVerdict(pair_id, num_matches, len(geometry.inlier_matches))


def _replace_geometry(
    database: pycolmap.Database,
    image_id1: int,
    image_id2: int,
    geometry: pycolmap.TwoViewGeometry | None,
) -> None:
    # write_two_view_geometry is a plain INSERT (fails on an existing row) and
    # update_two_view_geometry silently does nothing without one, so pick by existence.
    exists = database.exists_two_view_geometry(image_id1, image_id2)
    if geometry is None:
        if exists:
            database.delete_two_view_geometry(image_id1, image_id2)
    elif exists:
        database.update_two_view_geometry(image_id1, image_id2, geometry)
    else:
        database.write_two_view_geometry(image_id1, image_id2, geometry)

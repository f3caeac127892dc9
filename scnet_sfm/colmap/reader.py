"""``DatabaseReader``: read-only access through sqlite3, for evaluation and shared databases."""

from __future__ import annotations

import contextlib
import os
import sqlite3
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import DatabaseError
from .database import ImagePair
from .validate import check_colmap_schema, check_is_sqlite_file, read_only_connection


@contextlib.contextmanager
def open_read_only(path: str | os.PathLike[str]) -> Iterator[DatabaseReader]:
    """Read a COLMAP database without changing it: ``with open_read_only(path) as reader``.

    Goes through a read-only sqlite3 connection, so, unlike ``ColmapDatabase``, it writes no
    header, migrates nothing, works on read-only files and beside a running COLMAP, and leaves
    the file byte-identical (evaluation reads cached and shared databases this way).
    """
    path = Path(path)
    check_is_sqlite_file(path)
    try:
        with read_only_connection(path) as connection:
            check_colmap_schema(connection, path)
            yield DatabaseReader(connection, path)
    except sqlite3.Error as error:
        raise DatabaseError(f"cannot read {path} as a COLMAP database: {error}") from error


class DatabaseReader:
    """Read-only views of a COLMAP database as numpy arrays; made by ``open_read_only``.

    Blob layouts (COLMAP's schema): camera params float64; keypoints float32 ``rows x cols``
    (x, y first); matches and inlier matches uint32 ``rows x 2``.
    """

    def __init__(self, connection: sqlite3.Connection, path: Path) -> None:
        self.path = path
        self._connection = connection
        self._camera_of: dict[int, pycolmap.Camera] | None = None

    def cameras(self) -> dict[int, pycolmap.Camera]:
        """All cameras by camera id."""
        rows = self._connection.execute(
            "SELECT camera_id, model, width, height, params, prior_focal_length FROM cameras"
        )
        return {
            camera_id: pycolmap.Camera(
                camera_id=camera_id,
                model=model,
                width=width,
                height=height,
                params=np.frombuffer(params, dtype=np.float64).copy(),
                has_prior_focal_length=bool(prior),
            )
            for camera_id, model, width, height, params, prior in rows
        }

    def images(self) -> dict[int, tuple[str, int]]:
        """(name, camera_id) by image id."""
        rows = self._connection.execute("SELECT image_id, name, camera_id FROM images")
        return {image_id: (name, camera_id) for image_id, name, camera_id in rows}

    def camera_of(self, image_id: int) -> pycolmap.Camera:
        """The camera of an image (``ColmapDatabase.camera_of``)."""
        if self._camera_of is None:  # read once: a run asks for every pair's two cameras
            cameras = self.cameras()
            self._camera_of = {i: cameras[c] for i, (_, c) in self.images().items()}
        camera = self._camera_of.get(image_id)
        if camera is None:
            raise DatabaseError(f"{self.path} has no image with id {image_id}")
        return camera

    def iter_pairs(self, pair_ids: Iterable[int]) -> Iterator[ImagePair]:
        """Read pairs one at a time (``ColmapDatabase.iter_pairs``)."""
        query = "SELECT rows, data FROM matches WHERE pair_id = ?"
        for pair_id in pair_ids:
            rows, data = self._connection.execute(query, (pair_id,)).fetchone() or (0, b"")
            image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
            yield ImagePair(pair_id, image_id1, image_id2, _uint32_pairs(data, rows))

    def keypoints(self, image_id: int) -> np.ndarray:
        """(K, 2) float64 keypoint positions in pixels (COLMAP convention, as in
        ``ColmapDatabase.keypoints``); (0, 2) for an image without keypoints."""
        row = self._connection.execute(
            "SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (image_id,)
        ).fetchone()
        if row is None or not row[0]:
            return np.zeros((0, 2))
        rows, cols, data = row
        points = np.frombuffer(data, dtype=np.float32).reshape(rows, cols)[:, :2]
        return points.astype(np.float64)

    def num_keypoints(self) -> dict[int, int]:
        """Keypoint count by image id, for images with a keypoints row."""
        return dict(self._connection.execute("SELECT image_id, rows FROM keypoints"))

    def num_matches(self) -> dict[int, int]:
        """Raw match count by pair id, for pairs with matches (``ColmapDatabase.num_matches``)."""
        return dict(self._connection.execute("SELECT pair_id, rows FROM matches WHERE rows > 0"))

    def num_inliers(self) -> dict[int, int]:
        """Inlier count by pair id, for pairs whose geometry has inliers."""
        query = "SELECT pair_id, rows FROM two_view_geometries WHERE rows > 0"
        return dict(self._connection.execute(query))

    def matches(self) -> dict[int, np.ndarray]:
        """Raw matches by pair id, (M, 2) uint32 in stored order, for pairs with matches."""
        rows = self._connection.execute("SELECT pair_id, rows, data FROM matches WHERE rows > 0")
        return {pair_id: _uint32_pairs(data, count) for pair_id, count, data in rows}

    def inlier_matches(self) -> dict[int, np.ndarray]:
        """Inlier matches of the stored two-view geometries by pair id, (I, 2) uint32, for the
        pairs whose geometry has at least one inlier (``ColmapDatabase.verified_pair_ids``)."""
        rows = self._connection.execute(
            "SELECT pair_id, rows, data FROM two_view_geometries WHERE rows > 0"
        )
        return {pair_id: _uint32_pairs(data, count) for pair_id, count, data in rows}

    def attempted_pair_ids(self) -> set[int]:
        """Ids of the pairs with a matches row, empty ones included: COLMAP's matchers write an
        empty row for every pair they tried, so this is the set of pairs already matched."""
        return {pair_id for (pair_id,) in self._connection.execute("SELECT pair_id FROM matches")}

    def num_matched_pairs(self, min_matches: int = 1) -> int:
        """Pairs with at least ``min_matches`` raw matches."""
        query = "SELECT COUNT(*) FROM matches WHERE rows >= ?"
        return self._connection.execute(query, (max(min_matches, 1),)).fetchone()[0]

    def num_verified_pairs(self) -> int:
        """Pairs whose two-view geometry has at least one inlier (what mappers can use)."""
        query = "SELECT COUNT(*) FROM two_view_geometries WHERE rows > 0"
        return self._connection.execute(query).fetchone()[0]


def _uint32_pairs(data: bytes, rows: int) -> np.ndarray:
    return np.frombuffer(data, dtype=np.uint32).reshape(rows, 2).copy()

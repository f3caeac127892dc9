"""The only module that opens COLMAP databases.

Reading goes through ``pycolmap.Database`` and returns plain numpy arrays; writing replaces
two-view geometries inside one ``pycolmap.DatabaseTransaction`` per batch and never touches
raw matches. Validation (``check_database``) and copies use Python's ``sqlite3`` so that they
cannot modify the file: ``pycolmap.Database.open`` creates missing files, migrates old
schemas in place, needs the write lock, and writes to the file header even when nothing changes.

Two SQLite libraries
--------------------
pycolmap links its own SQLite; Python's sqlite3 is another copy. POSIX locks are per process,
so while one copy has the file open, the other closing a connection drops its locks (SQLite's
"multiple copies of SQLite in one process" corruption): seen here as "database disk image is
malformed" after pycolmap checkpointed a WAL that an open sqlite3 connection still used. Every
sqlite3 connection in this module is therefore closed before pycolmap opens the file.

Resume journal
--------------
pycolmap cannot run raw SQL, so the database cannot record which pairs this tool already
verified (a rejected pair has no geometry row, exactly like an unverified one). A sidecar file
``<database>.scnet-sfm.jsonl`` keeps that record: after each batch's transaction has committed,
one JSON line listing the batch's verdicts (pair id, raw match count, inliers written, 0 for a
rejection) is appended and fsynced: ``append_journal(db.path, db.write_geometries(items))``.
Resume skips ``db.completed_pair_ids()``; ``reset_journal`` forgets everything (--overwrite).

- A kill between commit and journal append only loses the journal line: those pairs are
  verified again, which is harmless because writes replace rows.
- A kill during the append leaves a torn line: readers skip lines that do not parse, and the
  next append first terminates the torn line so that it cannot swallow the new one.
- A journal can outlive its database (the database is rebuilt under the same name, restored
  from a backup, or lost its last commits to a power cut: COLMAP writes with synchronous=OFF).
  A journaled pair therefore only counts as done while the database still agrees with the
  verdict: same raw match count, and a geometry with the journaled inlier count (none for a
  rejection). See ``ColmapDatabase.completed_pair_ids``.

Copies made by ``backup_database`` and ``copy_database`` do not take the journal along; their
pairs would be verified again, never skipped wrongly.
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import sqlite3
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

JOURNAL_SUFFIX = ".scnet-sfm.jsonl"
REQUIRED_TABLES = ("cameras", "images", "keypoints", "matches", "two_view_geometries")

_SQLITE_MAGIC = b"SQLite format 3\x00"
# Long enough to ride out a COLMAP commit in progress, short enough not to hang a CLI call.
_LOCK_TIMEOUT_S = 0.5
# TwoViewGeometry.config is a plain int; it compares equal to these enum members.
_CONFIG = pycolmap.TwoViewGeometryConfiguration
# Mappers ignore these configurations, so writing them would only hide a caller's bug.
_UNUSABLE_CONFIGS = (_CONFIG.UNDEFINED, _CONFIG.DEGENERATE)


class DatabaseError(Exception):
    """A COLMAP database (or its journal) cannot be used; the message says why and what to do."""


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


@dataclass(frozen=True)
class PairVerdict:
    """What this tool wrote for one pair, as recorded in the journal.

    Attributes:
        pair_id: COLMAP pair id.
        num_matches: raw matches of the pair when it was verified.
        num_inliers: inlier matches written; 0 means the pair was rejected (no geometry).
    """

    pair_id: int
    num_matches: int
    num_inliers: int


# (image_id1, image_id2, geometry); None rejects the pair.
GeometryItem = tuple[int, int, pycolmap.TwoViewGeometry | None]


# --------------------------------------------------------------------------- validation


def check_database(path: str | os.PathLike[str], *, writable: bool = True) -> None:
    """Raise DatabaseError unless ``path`` is a COLMAP database with matches.

    The file is left byte-identical and no -wal/-shm file is left behind that was not there
    before. With ``writable`` the database must also accept a write transaction now, i.e.
    no other process (COLMAP) holds its write lock and the file is not read-only.
    """
    path = Path(path)
    _check_is_sqlite_file(path)
    try:
        with _read_only_connection(path) as connection:
            _check_colmap_schema(connection, path)
            _check_has_matches(connection, path)
            # Probing while the read-only connection is open keeps the probe from being the
            # last connection, which would checkpoint a leftover WAL into the file on close.
            if writable:
                _check_write_lock_free(path)
    except sqlite3.Error as error:
        raise DatabaseError(f"cannot use {path} as a COLMAP database: {error}") from error


def check_keypoints(path: str | os.PathLike[str]) -> None:
    """Raise DatabaseError unless every matched image has finite keypoints.

    Read with a read-only sqlite3 connection before pycolmap opens the file, so that bad
    input leaves the database byte-identical (pycolmap writes the header on open). Keypoints
    are stored as ``rows x cols`` float32 blobs; only the x, y columns are checked.
    """
    path = Path(path)
    with _read_only_connection(path) as connection:
        pair_ids = [
            row[0] for row in connection.execute("SELECT pair_id FROM matches WHERE rows > 0")
        ]
        matched = {i for pair_id in pair_ids for i in pycolmap.pair_id_to_image_pair(pair_id)}
        names = dict(connection.execute("SELECT image_id, name FROM images"))
        found = set()
        for image_id, rows, cols, data in connection.execute(
            "SELECT image_id, rows, cols, data FROM keypoints"
        ):
            if image_id not in matched or not rows:
                continue
            found.add(image_id)
            points = np.frombuffer(data, dtype=np.float32).reshape(rows, cols)[:, :2]
            if not np.isfinite(points).all():
                raise DatabaseError(
                    f"{path}: image {names.get(image_id, image_id)!r} has NaN or infinite "
                    "keypoints; re-run feature extraction for it"
                )
    missing = sorted(matched - found)
    if missing:
        shown = ", ".join(repr(names.get(i, i)) for i in missing[:3])
        raise DatabaseError(
            f"{path}: {len(missing)} matched image(s) have no keypoints ({shown}); "
            "re-run feature extraction"
        )


def _check_is_sqlite_file(path: Path) -> None:
    if not path.exists():
        raise DatabaseError(f"database not found: {path}")
    if path.is_dir():
        raise DatabaseError(f"{path} is a directory; pass the COLMAP database file inside it")
    try:
        with path.open("rb") as file:
            header = file.read(len(_SQLITE_MAGIC))
    except OSError as error:
        raise DatabaseError(f"cannot read {path}: {error.strerror}") from error
    if header != _SQLITE_MAGIC:
        raise DatabaseError(f"{path} is not an SQLite file, so not a COLMAP database")


def _check_colmap_schema(connection: sqlite3.Connection, path: Path) -> None:
    rows = connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'").fetchall()
    missing = sorted(set(REQUIRED_TABLES) - {name for (name,) in rows})
    if missing:
        raise DatabaseError(
            f"{path} is an SQLite file but not a COLMAP database "
            f"(missing tables: {', '.join(missing)})"
        )


def _check_has_matches(connection: sqlite3.Connection, path: Path) -> None:
    if connection.execute("SELECT 1 FROM matches WHERE rows > 0 LIMIT 1").fetchone() is None:
        raise DatabaseError(
            f"{path} has no matches; run COLMAP feature matching on it first "
            "(e.g. colmap exhaustive_matcher)"
        )


def _check_write_lock_free(path: Path) -> None:
    # BEGIN IMMEDIATE takes the write lock without writing anything; ROLLBACK releases it.
    probe = sqlite3.connect(path, timeout=_LOCK_TIMEOUT_S, isolation_level=None)
    try:
        probe.execute("BEGIN IMMEDIATE")
        probe.execute("ROLLBACK")
    except sqlite3.OperationalError as error:
        message = str(error)
        if "locked" in message or "busy" in message:
            raise DatabaseError(
                f"{path} is locked by another process (is COLMAP still running on it?); "
                "wait for it to finish and retry"
            ) from error
        if "readonly" in message:
            raise DatabaseError(f"{path} is read-only; work on a writable copy") from error
        raise
    finally:
        probe.close()


@contextlib.contextmanager
def _read_only_connection(path: Path) -> Iterator[sqlite3.Connection]:
    """A read-only sqlite3 connection that leaves no new -wal/-shm file behind.

    Reading a WAL database creates its -wal/-shm files, and a read-only connection cannot
    remove them. If they did not exist before, a plain connection is opened after the read:
    as the last connection it checkpoints the (empty) WAL and deletes both files.
    """
    sidecars = _wal_sidecars(path)
    had_sidecars = any(sidecar.exists() for sidecar in sidecars)
    connection = sqlite3.connect(
        f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=_LOCK_TIMEOUT_S
    )
    try:
        yield connection
    finally:
        connection.close()
        if not had_sidecars and any(sidecar.exists() for sidecar in sidecars):
            _close_wal(path)


def _close_wal(path: Path) -> None:
    cleaner = sqlite3.connect(path, timeout=_LOCK_TIMEOUT_S)
    try:
        cleaner.execute("PRAGMA schema_version").fetchone()  # opens the WAL, so close ends it
    finally:
        cleaner.close()


def _wal_sidecars(path: Path) -> tuple[Path, Path]:
    return Path(f"{path}-wal"), Path(f"{path}-shm")


# --------------------------------------------------------------------------- copies


def backup_database(
    path: str | os.PathLike[str], backup_path: str | os.PathLike[str] | None = None
) -> Path:
    """Copy the database to a backup that overwrites nothing, and return the backup's path.

    The backup goes to ``backup_path`` (default ``<path>.bak``); if that exists, to the first
    free name among ``<backup_path>1``, ``<backup_path>2``, ... The copy is consistent even
    while the database has an un-checkpointed WAL (sqlite3's online backup API).
    """
    path = Path(path)
    base = Path(backup_path) if backup_path is not None else Path(f"{path}.bak")
    target = next(
        candidate
        for candidate in (Path(f"{base}{suffix}") for suffix in _numbered_suffixes())
        if not candidate.exists()
    )
    _sqlite_copy(path, target)
    return target


def copy_database(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Copy a database to ``dst`` consistently (WAL included); ``dst`` must not exist."""
    dst = Path(dst)
    if dst.exists():
        raise DatabaseError(f"{dst} already exists; remove it or choose another output path")
    _sqlite_copy(Path(src), dst)


def fresh_copy(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Copy a database to ``dst`` after removing ``dst`` and its sidecars (journal, WAL,
    evaluation cache: every file whose name starts with ``dst``'s), so that a benchmark's
    verified copy starts from the raw database with nothing of an earlier run left."""
    dst = Path(dst)
    for stale in dst.parent.glob(f"{glob.escape(dst.name)}*"):
        stale.unlink()
    copy_database(src, dst)


def _numbered_suffixes() -> Iterator[str]:
    yield ""
    number = 1
    while True:
        yield str(number)
        number += 1


def _sqlite_copy(src: Path, dst: Path) -> None:
    _check_is_sqlite_file(src)
    # Copy under a temporary name first so that a crash never leaves a partial copy at dst.
    partial = dst.with_name(f"{dst.name}.partial")
    partial.unlink(missing_ok=True)
    try:
        with _read_only_connection(src) as source:
            target = sqlite3.connect(partial)
            try:
                source.backup(target)
            finally:
                target.close()  # last connection: folds the copy's WAL into the file
        with partial.open("rb") as file:
            os.fsync(file.fileno())
        os.replace(partial, dst)
    except sqlite3.Error as error:
        raise DatabaseError(f"cannot copy {src} to {dst}: {error}") from error
    finally:
        partial.unlink(missing_ok=True)


# --------------------------------------------------------------------------- journal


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


def journal_path(db_path: str | os.PathLike[str]) -> Path:
    """The resume journal that belongs to a database: ``<db_path>.scnet-sfm.jsonl``."""
    return Path(f"{db_path}{JOURNAL_SUFFIX}")


def load_journal(db_path: str | os.PathLike[str]) -> dict[int, PairVerdict]:
    """Verdicts recorded for a database, by pair id; the latest verdict of a pair wins.

    Lines that do not parse (a kill during an append) are skipped. A missing journal is empty.
    """
    path = journal_path(db_path)
    if not path.exists():
        return {}
    verdicts: dict[int, PairVerdict] = {}
    with path.open("rb") as file:
        for line in file:
            for verdict in _parse_journal_line(line):
                verdicts[verdict.pair_id] = verdict
    return verdicts


def _parse_journal_line(line: bytes) -> list[PairVerdict]:
    try:
        rows = json.loads(line)["pairs"]
        return [
            PairVerdict(int(pair_id), int(matches), int(inliers))
            for pair_id, matches, inliers in rows
        ]
    except (ValueError, KeyError, TypeError):
        return []


def append_journal(db_path: str | os.PathLike[str], verdicts: Sequence[PairVerdict]) -> None:
    """Append one batch's verdicts as one line and fsync it; call only after the commit."""
    if not verdicts:
        return
    rows = [[verdict.pair_id, verdict.num_matches, verdict.num_inliers] for verdict in verdicts]
    line = json.dumps({"pairs": rows}, separators=(",", ":")).encode() + b"\n"
    with journal_path(db_path).open("a+b") as journal:  # writes always go to the end
        size = journal.seek(0, os.SEEK_END)
        if size:
            journal.seek(size - 1)
            if journal.read(1) != b"\n":
                line = b"\n" + line  # end a torn line so that it cannot swallow this one
        journal.write(line)
        journal.flush()
        os.fsync(journal.fileno())


def reset_journal(db_path: str | os.PathLike[str]) -> None:
    """Forget every verdict of a database (for --overwrite): all pairs get verified again."""
    journal_path(db_path).unlink(missing_ok=True)


# --------------------------------------------------------------------------- database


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
        self._keypoint_cache_size = keypoint_cache_size
        self._keypoints: OrderedDict[int, np.ndarray] = OrderedDict()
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
        cached = self._keypoints.get(image_id)
        if cached is not None:
            self._keypoints.move_to_end(image_id)
            return cached
        points = np.array(self._database.read_keypoints(image_id)[:, :2], dtype=np.float64)
        points.setflags(write=False)  # shared through the cache
        self._keypoints[image_id] = points
        if len(self._keypoints) > self._keypoint_cache_size:
            self._keypoints.popitem(last=False)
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
        """Journaled pairs that need no new verification: the database still agrees with their
        journaled verdict (same raw match count, same inlier count, none for a rejection)."""
        num_matches = self.num_matches()
        num_inliers = dict(zip(*self._database.read_two_view_geometry_num_inliers(), strict=True))
        return {
            pair_id
            for pair_id, verdict in load_journal(self.path).items()
            if num_matches.get(pair_id) == verdict.num_matches
            and num_inliers.get(pair_id, 0) == verdict.num_inliers
        }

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


# --------------------------------------------------------------------------- read-only access


@contextlib.contextmanager
def open_read_only(path: str | os.PathLike[str]) -> Iterator[DatabaseReader]:
    """Read a COLMAP database without changing it: ``with open_read_only(path) as reader``.

    Goes through a read-only sqlite3 connection, so, unlike ``ColmapDatabase``, it writes no
    header, migrates nothing, works on read-only files and beside a running COLMAP, and leaves
    the file byte-identical (evaluation reads cached and shared databases this way).
    """
    path = Path(path)
    _check_is_sqlite_file(path)
    try:
        with _read_only_connection(path) as connection:
            _check_colmap_schema(connection, path)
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


PairingOptions = pycolmap.ExhaustivePairingOptions | pycolmap.SequentialPairingOptions
_PAIR_GENERATORS = {
    pycolmap.ExhaustivePairingOptions: pycolmap.ExhaustivePairGenerator,
    pycolmap.SequentialPairingOptions: pycolmap.SequentialPairGenerator,
}


def planned_pair_ids(path: str | os.PathLike[str], pairing: PairingOptions) -> set[int]:
    """Ids of the pairs that pycolmap's matcher would match under ``pairing``.

    Asks pycolmap's own pair generator rather than re-deriving its rules (sequential pairing
    depends on name order, overlap, quadratic overlap and rigs), so a resume check compares
    against exactly the pairs ``match_exhaustive`` / ``match_sequential`` would write.
    pycolmap opens the database, which writes its header: call it only on a database that the
    caller is about to match into anyway.
    """
    path = Path(path)
    _check_is_sqlite_file(path)
    generator_type = _PAIR_GENERATORS[type(pairing)]
    try:
        with pycolmap.Database.open(path) as database:
            pairs = generator_type(pairing, database).all_pairs()
    except RuntimeError as error:
        raise DatabaseError(f"pycolmap cannot open {path}: {error}") from error
    return {pycolmap.image_pair_to_pair_id(image_id1, image_id2) for image_id1, image_id2 in pairs}

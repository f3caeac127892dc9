"""Checks that a file is a usable COLMAP database, made with sqlite3 so that they change nothing."""

from __future__ import annotations

import contextlib
import os
import sqlite3
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import DatabaseError

REQUIRED_TABLES = ("cameras", "images", "keypoints", "matches", "two_view_geometries")

_SQLITE_MAGIC = b"SQLite format 3\x00"
# Long enough to ride out a COLMAP commit in progress, short enough not to hang a CLI call.
LOCK_TIMEOUT_S = 0.5


def check_database(path: str | os.PathLike[str], *, writable: bool = True) -> None:
    """Raise DatabaseError unless ``path`` is a COLMAP database with matches.

    The file is left byte-identical and no -wal/-shm file is left behind that was not there
    before. With ``writable`` the database must also accept a write transaction now: this
    process can write the file and its folder, and no other process (COLMAP) holds its
    write lock. Without it (a dry run, a copy) a read-only or locked database is fine.
    """
    path = Path(path)
    check_is_sqlite_file(path)
    if writable:
        check_writable(path)
    try:
        with read_only_connection(path) as connection:
            check_colmap_schema(connection, path)
            _check_has_matches(connection, path)
    except sqlite3.Error as error:
        raise DatabaseError(f"cannot use {path} as a COLMAP database: {error}") from error
    if writable:
        check_write_lock_free(path)


def check_keypoints(path: str | os.PathLike[str]) -> None:
    """Raise DatabaseError unless every matched image has finite keypoints.

    Read with a read-only sqlite3 connection before pycolmap opens the file, so that bad
    input leaves the database byte-identical (pycolmap writes the header on open). Keypoints
    are stored as ``rows x cols`` float32 blobs; only the x, y columns are checked.
    """
    path = Path(path)
    with read_only_connection(path) as connection:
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
            name = names.get(image_id, image_id)
            if _blob_size(data) != rows * cols * 4 or cols < 2:
                raise DatabaseError(
                    f"{path}: image {name!r} has a keypoints blob of {_blob_size(data)} bytes, "
                    f"not {rows} x {cols} float32; re-run feature extraction for it"
                )
            points = np.frombuffer(data, dtype=np.float32).reshape(rows, cols)[:, :2]
            if not np.isfinite(points).all():
                raise DatabaseError(
                    f"{path}: image {name!r} has NaN or infinite "
                    "keypoints; re-run feature extraction for it"
                )
    missing = sorted(matched - found)
    if missing:
        shown = ", ".join(repr(names.get(i, i)) for i in missing[:3])
        raise DatabaseError(
            f"{path}: {len(missing)} matched image(s) have no keypoints ({shown}); "
            "re-run feature extraction"
        )


def check_matches(path: str | os.PathLike[str]) -> None:
    """Raise DatabaseError naming the pair unless every matches row is a ``rows x 2`` uint32
    blob whose indices lie within both images' keypoints.

    pycolmap checks neither: a short blob stops it with an internal check message, and an
    index past the keypoints reads out of bounds. Run after ``check_keypoints`` (every matched
    image has keypoints), with sqlite3, so that bad input leaves the database byte-identical.
    """
    path = Path(path)
    with read_only_connection(path) as connection:
        problem = _first_matches_problem(connection)
    # Raised once the connection is closed: a live cursor would keep its WAL files open.
    if problem:
        raise DatabaseError(f"{path}: {problem}; re-run matching for it")


def _first_matches_problem(connection: sqlite3.Connection) -> str:
    names = dict(connection.execute("SELECT image_id, name FROM images"))
    num_keypoints = dict(connection.execute("SELECT image_id, rows FROM keypoints"))
    query = "SELECT pair_id, rows, cols, data FROM matches WHERE rows > 0"
    for pair_id, count, cols, data in connection.execute(query):
        images = [
            (names.get(i, i), num_keypoints.get(i, 0))
            for i in pycolmap.pair_id_to_image_pair(pair_id)
        ]
        problem = _matches_problem(count, cols, data, images)
        if problem:
            return f"pair ({', '.join(repr(name) for name, _ in images)}) {problem}"
    return ""


def _matches_problem(rows: int, cols: int, data: bytes | None, images: list[tuple]) -> str:
    """What is wrong with one matches row, "" if nothing; ``images``: (name, keypoint count)."""
    if cols != 2 or _blob_size(data) != rows * 2 * 4:
        return f"has a matches blob of {_blob_size(data)} bytes, not {rows} x 2 uint32"
    matches = np.frombuffer(data, dtype=np.uint32).reshape(rows, 2)
    for column, (name, count) in enumerate(images):
        largest = int(matches[:, column].max())
        if largest >= count:
            return f"matches keypoint {largest} of {name!r}, which has {count} keypoints"
    return ""


def _blob_size(data: bytes | None) -> int:
    return 0 if data is None else len(data)


def check_is_sqlite_file(path: Path) -> None:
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


def check_colmap_schema(connection: sqlite3.Connection, path: Path) -> None:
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
    probe = sqlite3.connect(path, timeout=LOCK_TIMEOUT_S, isolation_level=None)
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
        raise
    finally:
        probe.close()


def check_writable(path: Path) -> None:
    """Raise DatabaseError unless this process can write the database and its folder."""
    problem = write_access_problem(path)
    if problem:
        raise DatabaseError(f"{problem}; make it writable or write a copy with --output")


def check_write_lock_free(path: Path) -> None:
    """Raise DatabaseError if another process (COLMAP) holds the database's write lock."""
    try:
        # Probing while a read-only connection has the WAL open (a connection opens it at its
        # first read) keeps the probe from being the last connection, which would checkpoint
        # a leftover WAL into the file on close.
        with read_only_connection(path) as connection:
            connection.execute("PRAGMA schema_version").fetchone()
            _check_write_lock_free(path)
    except sqlite3.Error as error:
        raise DatabaseError(f"cannot use {path} as a COLMAP database: {error}") from error


def write_access_problem(path: Path) -> str:
    """Why this process cannot change the database, "" if it can.

    Tried for real, creating nothing visible: permission bits say nothing about root, ACLs or
    read-only mounts, and a lock probe passes on a read-only WAL database. The folder counts
    too: SQLite creates its -wal/-shm (or -journal) files beside the database, and a run its
    backup and lock there.
    """
    try:
        os.close(os.open(path, os.O_RDWR))
    except OSError as error:
        return f"{path} is read-only ({error.strerror})"
    try:
        with tempfile.TemporaryFile(dir=path.parent):  # O_TMPFILE: no name is ever made
            pass
    except OSError as error:
        return (
            f"{path} is writable but its folder {path.parent} is not ({error.strerror}), "
            "and SQLite must create its -wal and -shm files there"
        )
    return ""


def is_wal(path: Path) -> bool:
    """Whether the database is in WAL mode (header bytes 18-19: file format versions 2)."""
    with path.open("rb") as file:
        return file.read(20)[18:20] == b"\x02\x02"


@contextlib.contextmanager
def read_only_connection(path: Path) -> Iterator[sqlite3.Connection]:
    """A read-only sqlite3 connection that leaves no new -wal/-shm file behind.

    Reading a WAL database creates its -wal/-shm files, and a read-only connection cannot
    remove them. If they did not exist before, a plain connection is opened after the read:
    as the last connection it checkpoints the (empty) WAL and deletes both files. Where this
    process cannot do that (a read-only file or folder), the database is read as immutable
    instead, which creates no file: without a -wal the file holds every committed change.
    """
    sidecars = wal_sidecars(path)
    had_sidecars = any(sidecar.exists() for sidecar in sidecars)
    immutable = not had_sidecars and is_wal(path) and bool(write_access_problem(path))
    connection = sqlite3.connect(
        f"{path.resolve().as_uri()}?mode=ro{'&immutable=1' if immutable else ''}",
        uri=True,
        timeout=LOCK_TIMEOUT_S,
    )
    try:
        yield connection
    finally:
        connection.close()
        if not had_sidecars and any(sidecar.exists() for sidecar in sidecars):
            _close_wal(path)


def _close_wal(path: Path) -> None:
    cleaner = sqlite3.connect(path, timeout=LOCK_TIMEOUT_S)
    try:
        cleaner.execute("PRAGMA schema_version").fetchone()  # opens the WAL, so close ends it
    finally:
        cleaner.close()


def wal_sidecars(path: Path) -> tuple[Path, Path]:
    return Path(f"{path}-wal"), Path(f"{path}-shm")

"""Backups and copies of a database, WAL sidecars included, made through sqlite3."""

from __future__ import annotations

import glob
import os
import shutil
import sqlite3
from pathlib import Path

from ..errors import DatabaseError
from .validate import check_is_sqlite_file, read_only_connection


def backup_database(
    path: str | os.PathLike[str], backup_path: str | os.PathLike[str] | None = None
) -> tuple[Path, bool]:
    """Copy the database to ``backup_path`` (default ``<path>.bak``) unless a backup is there.

    A backup found there was made by an earlier run, before it changed anything: it holds the
    original, which later runs must neither replace nor pile up copies beside. The copy is
    consistent even while the database has an un-checkpointed WAL (sqlite3's online backup
    API).

    Returns:
        The backup's path and whether it was made now.
    """
    path = Path(path)
    target = Path(backup_path) if backup_path is not None else Path(f"{path}.bak")
    if target.exists():
        return target, False
    _sqlite_copy(path, target)
    return target, True


def copy_database(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Copy a database to ``dst`` consistently (WAL included); ``dst`` must not exist."""
    dst = Path(dst)
    if dst.exists():
        raise DatabaseError(f"{dst} already exists; remove it or choose another output path")
    _sqlite_copy(Path(src), dst)


def fresh_copy(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Copy a database to ``dst`` after removing ``dst`` and its sidecars (journal, WAL,
    evaluation cache, shard folder: everything whose name starts with ``dst``'s), so that a
    benchmark's verified copy starts from the raw database with nothing of an earlier run
    left."""
    dst = Path(dst)
    for stale in dst.parent.glob(f"{glob.escape(dst.name)}*"):
        if stale.is_dir():
            shutil.rmtree(stale)
        else:
            stale.unlink()
    copy_database(src, dst)


def _sqlite_copy(src: Path, dst: Path) -> None:
    check_is_sqlite_file(src)
    # Copy under a temporary name first so that a crash never leaves a partial copy at dst.
    partial = dst.with_name(f"{dst.name}.partial")
    partial.unlink(missing_ok=True)
    try:
        with read_only_connection(src) as source:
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

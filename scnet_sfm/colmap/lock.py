"""One writing run per database at a time: an exclusive lock on ``<database>.scnet-sfm.lock``.

Two runs on one database would each verify every pair, journal it and back it up. SQLite's
own lock lasts one transaction, so it cannot keep them apart. ``flock`` locks belong to the
open file, and the OS drops them when their process dies (kill -9 included): a lock file left
behind by a killed run is never a stale lock.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from ..errors import DatabaseError

LOCK_SUFFIX = ".scnet-sfm.lock"


def lock_path(db_path: str | os.PathLike[str]) -> Path:
    """The lock file of a database: ``<db_path>.scnet-sfm.lock``."""
    return Path(f"{db_path}{LOCK_SUFFIX}")


@contextlib.contextmanager
def exclusive_run(db_path: str | os.PathLike[str]) -> Iterator[None]:
    """Hold the database's run lock for the block; DatabaseError at once if another run holds
    it. The lock file is removed on exit."""
    path = lock_path(db_path)
    handle = _acquire(path, db_path)
    try:
        yield
    finally:
        # Unlinked while still held, so that a run that opened it meanwhile sees it replaced.
        path.unlink(missing_ok=True)
        handle.close()


def _acquire(path: Path, db_path: str | os.PathLike[str]) -> IO[bytes]:
    while True:
        handle = path.open("ab")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            raise DatabaseError(
                f"another scnet-sfm run is writing to {db_path} (it holds {path}); "
                "wait for it to finish"
            ) from None
        # A file its holder unlinked before releasing is no longer the lock: open it again.
        if _same_file(handle, path):
            return handle
        handle.close()


def _same_file(handle: IO[bytes], path: Path) -> bool:
    try:
        return os.path.samestat(os.stat(path), os.fstat(handle.fileno()))
    except FileNotFoundError:
        return False

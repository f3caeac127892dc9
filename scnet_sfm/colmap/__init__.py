"""The only code that opens COLMAP databases.

Reading goes through ``pycolmap.Database`` and returns plain numpy arrays; writing replaces
two-view geometries inside one ``pycolmap.DatabaseTransaction`` per batch and never touches
raw matches. Validation (``check_database``) and copies use Python's ``sqlite3`` so that they
cannot modify the file: ``pycolmap.Database.open`` creates missing files, migrates old
schemas in place, needs the write lock, and writes to the file header even when nothing changes.

- ``validate``: checks that a file is a usable COLMAP database, before anything opens it;
- ``copies``: backups and copies that take WAL sidecars along;
- ``journal``: the sidecar record of verified pairs that makes a re-run resume;
- ``lock``: one writing run per database at a time;
- ``database``: ``ColmapDatabase``, read-write through pycolmap;
- ``reader``: ``DatabaseReader``, read-only through sqlite3;
- ``pairing``: the pairs pycolmap's matchers would match;
- ``model``: sparse models (read, relative poses of their images).

Two SQLite libraries
--------------------
pycolmap links its own SQLite; Python's sqlite3 is another copy. POSIX locks are per process,
so while one copy has the file open, the other closing a connection drops its locks (SQLite's
"multiple copies of SQLite in one process" corruption): seen here as "database disk image is
malformed" after pycolmap checkpointed a WAL that an open sqlite3 connection still used. Every
sqlite3 connection in this package is therefore closed before pycolmap opens the file.
"""

from ..errors import DatabaseError
from .copies import backup_database, copy_database, fresh_copy
from .database import ColmapDatabase, GeometryItem, ImagePair
from .journal import (
    PairVerdict,
    append_graph_done,
    append_journal,
    completed_pair_ids,
    graph_is_current,
    journal_path,
    load_journal,
    reset_journal,
)
from .lock import exclusive_run, lock_path
from .model import cam2_from_cam1, read_model
from .pairing import PairingOptions, planned_pair_ids
from .reader import DatabaseReader, open_read_only
from .validate import (
    check_database,
    check_keypoints,
    check_matches,
    check_writable,
    check_write_lock_free,
)

__all__ = [
    "ColmapDatabase",
    "DatabaseError",
    "DatabaseReader",
    "GeometryItem",
    "ImagePair",
    "PairVerdict",
    "PairingOptions",
    "append_graph_done",
    "append_journal",
    "backup_database",
    "cam2_from_cam1",
    "check_database",
    "check_keypoints",
    "check_matches",
    "check_writable",
    "check_write_lock_free",
    "completed_pair_ids",
    "copy_database",
    "exclusive_run",
    "fresh_copy",
    "graph_is_current",
    "journal_path",
    "load_journal",
    "lock_path",
    "open_read_only",
    "planned_pair_ids",
    "read_model",
    "reset_journal",
]

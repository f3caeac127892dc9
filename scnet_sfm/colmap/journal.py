"""Resume journal

--------------
pycolmap cannot run raw SQL, so the database cannot record which pairs this tool already
verified (a rejected pair has no geometry row, exactly like an unverified one). A sidecar file
``<database>.scnet-sfm.jsonl`` keeps that record: after each batch's transaction has committed,
one JSON line listing the batch's verdicts (pair id, raw match count, inliers written, 0 for a
rejection) is appended and fsynced: ``append_journal(db.path, db.write_geometries(items))``.
Resume skips ``completed_pair_ids``; ``reset_journal`` forgets everything (--overwrite).
Once the view-graph stage has written its rejections (journaled like any verdict), a line
``{"graph": true}`` records that it ran over every verdict before it: ``graph_is_current``
tells a later run that nothing changed since, so it neither runs the stage again nor touches
the file. A kill before that line leaves the stage due, and it runs again over what is left.

- A kill between commit and journal append only loses the journal line: those pairs are
  verified again, which is harmless because writes replace rows.
- A kill during the append leaves a torn line: readers skip lines that do not parse, and the
  next append first terminates the torn line so that it cannot swallow the new one.
- A journal can outlive its database (the database is rebuilt under the same name, restored
  from a backup, or lost its last commits to a power cut: COLMAP writes with synchronous=OFF).
  A journaled pair therefore only counts as done while the database still agrees with the
  verdict: same raw match count, and a geometry with the journaled inlier count (none for a
  rejection). See ``completed_pair_ids``.

Copies made by ``backup_database`` and ``copy_database`` do not take the journal along; their
pairs would be verified again, never skipped wrongly.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

JOURNAL_SUFFIX = ".scnet-sfm.jsonl"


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
    _append_line(db_path, {"pairs": rows})


def append_graph_done(db_path: str | os.PathLike[str]) -> None:
    """Record that the view-graph stage ran over every verdict journaled so far."""
    _append_line(db_path, {"graph": True})


def graph_is_current(db_path: str | os.PathLike[str]) -> bool:
    """Whether the last record of the journal is the view-graph stage's (see the module
    docstring); False without a journal."""
    path = journal_path(db_path)
    if not path.exists():
        return False
    last = None
    with path.open("rb") as file:
        for line in file:
            try:
                last = json.loads(line)
            except ValueError:
                continue  # a torn line
    return isinstance(last, dict) and last.get("graph") is True


def _append_line(db_path: str | os.PathLike[str], record: dict) -> None:
    """Append one JSON record as one line and fsync it."""
    line = json.dumps(record, separators=(",", ":")).encode() + b"\n"
    with journal_path(db_path).open("a+b") as journal:  # writes always go to the end
        size = journal.seek(0, os.SEEK_END)
        if size:
            journal.seek(size - 1)
            if journal.read(1) != b"\n":
                line = b"\n" + line  # end a torn line so that it cannot swallow this one
        journal.write(line)
        journal.flush()
        os.fsync(journal.fileno())


def completed_pair_ids(
    db_path: str | os.PathLike[str], num_matches: dict[int, int], num_inliers: dict[int, int]
) -> set[int]:
    """Journaled pairs that need no new verification: the database still agrees with their
    journaled verdict (same raw match count, same inlier count, none for a rejection).

    ``num_matches`` and ``num_inliers`` are the database's, by pair id.
    """
    return {
        pair_id
        for pair_id, verdict in load_journal(db_path).items()
        if num_matches.get(pair_id) == verdict.num_matches
        and num_inliers.get(pair_id, 0) == verdict.num_inliers
    }


def reset_journal(db_path: str | os.PathLike[str]) -> None:
    """Forget every verdict of a database (for --overwrite): all pairs get verified again."""
    journal_path(db_path).unlink(missing_ok=True)

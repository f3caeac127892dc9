"""Shard files: the verdicts of a part of the pairs, written by a process that does not write
the database (a torchrun rank, a ``--shard i/n`` job) and committed later by the one writer.

SQLite has one writer, so a process that only computes verdicts puts them in its own shard
folder, ``<shard dir>/<i>-of-<n>/`` (the shard dir defaults to
``<database>.scnet-sfm-shards``), and the writer (``scnet-sfm verify --merge``, or rank 0 of a
torchrun job once every rank has finished) commits them in its usual journaled transactions.

- A pair belongs to shard ``i`` of ``n`` by a hash of its pair id: shards are disjoint,
  balanced and the same in every run, whatever is done already.
- Each finished batch is one HDF5 file, written under a temporary name, flushed and renamed.
  An HDF5 file written in place can be left unreadable by a kill -9 in the middle of a write;
  a renamed file is whole or absent, so a killed process loses only its unfinished batch.
- ``progress.json`` in each shard folder says how far it is (pairs done and to do, pid, host).
- Every batch file records the settings that made its verdicts (the decision rule and a hash
  of the weights). The writer refuses verdicts of other settings instead of mixing them, and
  drops a verdict whose pair's raw matches changed since (its match count differs).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import socket
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import h5py
import numpy as np
import pycolmap

from ..colmap.lock import LOCK_SUFFIX, exclusive_run
from ..errors import ConfigError, DatabaseError
from ..model.weights import default_weights_path
from .graph import GraphOptions
from .options import VerifyOptions

SHARDS_SUFFIX = ".scnet-sfm-shards"
PROGRESS_NAME = "progress.json"
_FORMAT = 2


@dataclass(frozen=True)
class Shard:
    """Shard ``index`` of ``count``: the pairs whose pair-id hash is ``index`` modulo ``count``."""

    index: int
    count: int

    def __post_init__(self) -> None:
        if not 0 <= self.index < self.count:
            raise ConfigError(f"shard must be i/n with 0 <= i < n, got {self.index}/{self.count}")

    @classmethod
    def parse(cls, text: str) -> Shard:
        """``"2/8"`` -> Shard(2, 8)."""
        index, _, count = text.partition("/")
        try:
            return cls(int(index), int(count))
        except ValueError:
            raise ConfigError(f"shard must be i/n (e.g. 0/4), got {text!r}") from None

    @property
    def name(self) -> str:
        return f"{self.index}-of-{self.count}"

    def owns(self, pair_id: int) -> bool:
        # crc32 rather than pair_id % count: pair ids are 2147483647 * id1 + id2, whose residues
        # follow the image ids, so a plain modulo can put whole images in one shard.
        return zlib.crc32(int(pair_id).to_bytes(8, "little")) % self.count == self.index


@dataclass(frozen=True)
class DecidedPair:
    """One pair's verdict, on its way to the database or to a shard file.

    Attributes:
        image_id1, image_id2: the pair, in stored order.
        num_matches: its raw match count when it was verified.
        geometry: what to write; None rejects the pair.
        scored: False when the network's scores were non-finite (COLMAP's plain estimation
            decided it).
        decisive: whether the cascade decided it without the network.
    """

    image_id1: int
    image_id2: int
    num_matches: int
    geometry: pycolmap.TwoViewGeometry | None
    scored: bool = True
    decisive: bool = False

    @property
    def pair_id(self) -> int:
        return pycolmap.image_pair_to_pair_id(self.image_id1, self.image_id2)

    @property
    def item(self) -> tuple[int, int, pycolmap.TwoViewGeometry | None]:
        """What ``ColmapDatabase.write_geometries`` takes."""
        return self.image_id1, self.image_id2, self.geometry


def default_shard_dir(db_path: str | os.PathLike[str]) -> Path:
    """Where shard folders of a database go unless told: ``<database>.scnet-sfm-shards``."""
    return Path(f"{db_path}{SHARDS_SUFFIX}")


def settings_of(options: VerifyOptions) -> str:
    """What a verdict depends on: the decision rule and the weights' content. The view-graph
    options are left out: the stage runs after the merge, over every verdict together."""
    weights = options.weights or default_weights_path()
    rule = asdict(replace(options, weights=None, use_graph=True, graph=GraphOptions()))
    digest = hashlib.sha256(Path(weights).read_bytes()).hexdigest()[:16] if weights else "none"
    return json.dumps({"rule": rule, "weights_sha256": digest}, sort_keys=True, default=str)


def batch_files(shard_dir: Path) -> list[Path]:
    """Every finished batch file under ``shard_dir``, shard by shard, in written order."""
    return sorted(shard_dir.glob("*-of-*/batch-*.h5"))


class ShardWriter:
    """Writes one shard's verdicts, a batch file at a time (see the module docstring)."""

    def __init__(self, folder: Path, settings: str, pairs_total: int):
        self.folder = folder
        self.settings = settings
        self.pairs_total = pairs_total
        self.pairs_done = 0
        folder.mkdir(parents=True, exist_ok=True)
        self._next = 1 + max(
            (int(p.stem.split("-")[1]) for p in folder.glob("batch-*.h5")), default=0
        )

    def write(self, verdicts: Sequence[DecidedPair]) -> None:
        """One batch file, then the progress file."""
        if not verdicts:
            return
        path = self.folder / f"batch-{self._next:08d}.h5"
        partial = path.with_name(f".{path.name}.partial")
        with h5py.File(partial, "w") as handle:
            write_verdicts(handle, verdicts, self.settings)
        with partial.open("rb") as written:
            os.fsync(written.fileno())
        partial.replace(path)
        self._next += 1
        self.pairs_done += len(verdicts)
        self._write_progress()

    def _write_progress(self) -> None:
        progress = {
            "pairs_done": self.pairs_done,
            "pairs_total": self.pairs_total,
            "pid": os.getpid(),
            "host": socket.gethostname(),
        }
        partial = self.folder / f".{PROGRESS_NAME}.partial"
        partial.write_text(json.dumps(progress) + "\n")
        partial.replace(self.folder / PROGRESS_NAME)


def write_verdicts(handle: h5py.File, verdicts: Sequence[DecidedPair], settings: str) -> None:
    """Verdicts as arrays: absent matrices and poses are NaN, inliers are concatenated."""
    handle.attrs["format"] = _FORMAT
    handle.attrs["settings"] = settings
    geometries = [v.geometry for v in verdicts]
    handle["pairs"] = np.array([(v.image_id1, v.image_id2) for v in verdicts], dtype=np.int64)
    handle["num_matches"] = np.array([v.num_matches for v in verdicts], dtype=np.int64)
    handle["scored"] = np.array([v.scored for v in verdicts], dtype=bool)
    handle["decisive"] = np.array([v.decisive for v in verdicts], dtype=bool)
    handle["config"] = np.array([int(g.config) if g else 0 for g in geometries], dtype=np.int32)
    for name in ("E", "F", "H"):
        handle[name] = np.stack([_matrix(g, name) for g in geometries])
    handle["cam2_from_cam1"] = np.stack([_pose(g) for g in geometries])
    inliers = [
        np.asarray(g.inlier_matches if g else np.zeros((0, 2)), np.uint32) for g in geometries
    ]
    handle["num_inliers"] = np.array([len(i) for i in inliers], dtype=np.int64)
    handle["inliers"] = np.concatenate([i.reshape(-1, 2) for i in inliers])


def _matrix(geometry: pycolmap.TwoViewGeometry | None, name: str) -> np.ndarray:
    value = getattr(geometry, name) if geometry is not None else None
    return np.full((3, 3), np.nan) if value is None else np.asarray(value, np.float64)


def _pose(geometry: pycolmap.TwoViewGeometry | None) -> np.ndarray:
    pose = geometry.cam2_from_cam1 if geometry is not None else None
    if pose is None:
        return np.full(7, np.nan)
    return np.r_[pose.rotation.quat, pose.translation].astype(np.float64)


def read_verdicts(path: Path, settings: str) -> list[DecidedPair]:
    """The verdicts of one batch file; DatabaseError if they were made with other settings."""
    with h5py.File(path, "r") as handle:
        check_settings(path, handle.attrs["settings"], settings)
        data = {name: handle[name][()] for name in handle}
    ends = np.cumsum(data["num_inliers"])
    verdicts = []
    for row, ((id1, id2), end) in enumerate(zip(data["pairs"], ends, strict=True)):
        inliers = data["inliers"][end - data["num_inliers"][row] : end]
        geometry = _geometry(data, row, inliers) if data["config"][row] else None
        verdicts.append(
            DecidedPair(
                int(id1),
                int(id2),
                int(data["num_matches"][row]),
                geometry,
                bool(data["scored"][row]),
                bool(data["decisive"][row]),
            )
        )
    return verdicts


def _geometry(data: dict, row: int, inliers: np.ndarray) -> pycolmap.TwoViewGeometry:
    geometry = pycolmap.TwoViewGeometry()
    geometry.config = int(data["config"][row])
    for name in ("E", "F", "H"):
        if np.isfinite(data[name][row]).all():
            setattr(geometry, name, data[name][row])
    pose = data["cam2_from_cam1"][row]
    if np.isfinite(pose).all():
        geometry.cam2_from_cam1 = pycolmap.Rigid3d(pycolmap.Rotation3d(pose[:4]), pose[4:])
    geometry.inlier_matches = inliers.astype(np.uint32)
    return geometry


def check_settings(path: Path, found: str, expected: str) -> None:
    if found != expected:
        raise DatabaseError(
            f"{path} holds verdicts made with other settings (weights or decision rule); "
            f"merge them with those settings, or delete {path.parent.parent} to verify again"
        )


def finished_pair_ids(shard_dir: Path, settings: str) -> dict[int, int]:
    """Raw match count by pair id of every verdict in ``shard_dir``'s batch files (all shards,
    of any count), so that a new run skips them. DatabaseError for other settings."""
    finished = {}
    for path in batch_files(shard_dir):
        with h5py.File(path, "r") as handle:
            check_settings(path, handle.attrs["settings"], settings)
            pairs, counts = handle["pairs"][()], handle["num_matches"][()]
        finished.update(
            (pycolmap.image_pair_to_pair_id(int(a), int(b)), int(c))
            for (a, b), c in zip(pairs, counts, strict=True)
        )
    return finished


def iter_batches(shard_dir: Path, settings: str) -> Iterator[tuple[Path, list[DecidedPair]]]:
    """(batch file, its verdicts), file by file, so that memory holds one batch."""
    for path in batch_files(shard_dir):
        yield path, read_verdicts(path, settings)


def remove_shard_dir(shard_dir: Path) -> None:
    """Remove the shard dir once every batch in it is committed and no job is writing into
    it (a ``--merge`` may run while shard jobs still do)."""
    if not shard_dir.is_dir():
        return
    names = {path.name.removesuffix(LOCK_SUFFIX) for path in shard_dir.iterdir()}
    with contextlib.ExitStack() as held:
        for name in names:
            if any((shard_dir / name).glob("batch-*.h5")):
                return
            try:
                held.enter_context(exclusive_run(shard_dir / name))
            except DatabaseError:  # its job holds the lock: it is still running
                return
        shutil.rmtree(shard_dir)

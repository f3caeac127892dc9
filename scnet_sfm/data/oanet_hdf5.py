"""OANet-style YFCC100M / SUN3D dumps (e.g. yfcc-sift-2000-train.hdf5) as PairRecords.

Layout read: top-level groups ``xs``, ``ys``, ``Rs``, ``ts`` (others, such as ratios, mutuals,
cx1s, f1s, are ignored); inside each, one dataset per pair named "0", "1", ...:

- xs/i (1, N, 4) (or (N, 4)) normalized x1, y1, x2, y2;
- ys/i (N, 1) or (N, 2) squared symmetric epipolar distance under the ground truth; with two
  columns the last one is the distance (label = distance < 1e-4);
- Rs/i (3, 3) relative rotation and ts/i (3, 1) unit relative translation, x2 = R x1 + t.

``convert_oanet(src, dst)`` writes them in our layout (scnet_sfm.data.dataset), pair i under
the name pair_<i>, E = [t]x R, source = the dump's file stem, so that a run with
``data.train`` pointing at the converted file trains the paper's exact setting.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from ..data.dataset import PairRecord, write_pairs
from ..epipolar import essential_from_pose
from ..errors import DataError

REQUIRED_GROUPS = ("xs", "ys", "Rs", "ts")


def oanet_pair_names(handle: h5py.File, path: Path) -> list[str]:
    """The pair dataset names "0", "1", ... in numeric order, checked across the groups."""
    missing = [name for name in REQUIRED_GROUPS if name not in handle]
    if missing:
        raise DataError(
            f"{path} is not an OANet dump: no group {missing[0]!r} "
            f"(needs {', '.join(REQUIRED_GROUPS)})"
        )
    names = sorted(handle["xs"].keys(), key=_pair_index)
    for group in REQUIRED_GROUPS[1:]:
        if set(handle[group].keys()) != set(names):
            raise DataError(f"{path}: groups xs and {group} hold different pairs")
    return names


def _pair_index(name: str) -> int:
    if not name.isdigit():
        raise DataError(f"OANet pair names are integers, got {name!r}")
    return int(name)


def read_oanet(path: str | Path, source: str | None = None) -> Iterator[PairRecord]:
    """Yield the dump's pairs in index order; ``source`` defaults to the file stem."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"OANet dump not found: {path}")
    with h5py.File(path, "r") as handle:
        for name in oanet_pair_names(handle, path):
            yield oanet_record(handle, name, source or path.stem)


def oanet_record(handle: h5py.File, name: str, source: str) -> PairRecord:
    """One pair of an open dump as a PairRecord (shapes are checked by PairRecord.check)."""
    corr = np.asarray(handle["xs"][name], dtype=np.float32)
    ys = np.asarray(handle["ys"][name], dtype=np.float32)
    rotation = np.asarray(handle["Rs"][name], dtype=np.float64).reshape(3, 3)
    translation = np.asarray(handle["ts"][name], dtype=np.float64).reshape(3)
    if corr.ndim == 3:
        corr = corr[0]
    distances = ys[:, -1] if ys.ndim == 2 else ys
    record = PairRecord(
        corr,
        distances,
        essential_from_pose(rotation, translation),
        rotation,
        translation,
        source=source,
        name=f"pair_{int(name):07d}",
    )
    record.check()
    return record


def convert_oanet(src: str | Path, dst: str | Path, overwrite: bool = False) -> int:
    """Convert an OANet dump to a pairs file of our layout; returns the pairs written."""
    return write_pairs(
        dst, read_oanet(src), attrs={"converted_from": str(Path(src).name)}, overwrite=overwrite
    )

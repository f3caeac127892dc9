"""Training pairs on disk: one HDF5 layout for synthetic and real data, a Dataset and a collate.

Layout (h5py), one file per split::

    /                      attrs: format = "scnet-sfm-pairs", version = 1, and the writer's
                           free-form attrs (write_synthetic stores its generator as JSON)
    /<pair name>/          one group per pair; the sorted names are the dataset order
        corr       [N, 4] float32  x1, y1, x2, y2 in normalized camera coordinates
        distances  [N]    float32  squared symmetric epipolar distance under the true
                                   geometry; a correspondence is an inlier if < 1e-4.
                                   Writers that know the exact correspondence (rendered
                                   scenes) give matches it proves wrong 1.0, however close
                                   to their epipolar line they lie
        E          [3, 3] float64  true essential matrix, x2^T E x1 = 0 in corr's coordinates
                                   (for corr normalized with a guessed focal length, the
                                   matrix of those coordinates), unit Frobenius norm
        R          [3, 3] float64  true relative rotation, x2 = R x1 + t
        t          [3]    float64  true relative translation, unit norm
        attrs:     source (str: "synthetic", "rendered", a dataset or scene name), image1,
                   image2 (str, empty when the pair has no images), any other writer attrs

Pairs have different N. :func:`collate_pairs` pads a batch to its largest N with a boolean
mask (True = real correspondence, the model's ``mask``), after optionally subsampling pairs
above a maximum N; the subsample of a pair depends only on (seed, epoch, pair index), so it is
the same whatever the batch order, the number of workers or a resumed run.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import DataError
from .synthetic import SyntheticDatasetOptions, random_training_pair

FORMAT = "scnet-sfm-pairs"
VERSION = 1
# Distance given to padded entries: far above any inlier threshold, finite so no NaN can arise.
PAD_DISTANCE = 1.0


@dataclass(frozen=True)
class PairRecord:
    """One pair to write. Arrays as in the module docstring; ``name`` defaults to pair_<index>."""

    corr: np.ndarray
    distances: np.ndarray
    E: np.ndarray
    R: np.ndarray
    t: np.ndarray
    source: str = ""
    image1: str = ""
    image2: str = ""
    name: str = ""
    attrs: dict = field(default_factory=dict)

    def check(self) -> None:
        n = len(self.corr)
        expected = {
            "corr": (n, 4),
            "distances": (n,),
            "E": (3, 3),
            "R": (3, 3),
            "t": (3,),
        }
        for key, shape in expected.items():
            if np.shape(getattr(self, key)) != shape:
                raise DataError(
                    f"pair {self.name!r}: {key} has shape "
                    f"{np.shape(getattr(self, key))}, expected {shape}"
                )
        if "/" in self.name:
            raise DataError(f"pair name {self.name!r} must not contain '/'")


@contextmanager
def _new_pairs_file(path: Path, attrs: dict | None) -> Iterator[h5py.File]:
    """An open pairs file with its root attrs; it appears under ``path`` only when complete,
    so a crashed writer never leaves a truncated file under the real name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with h5py.File(tmp, "w") as handle:
        handle.attrs["format"] = FORMAT
        handle.attrs["version"] = VERSION
        for key, value in (attrs or {}).items():
            handle.attrs[key] = value
        yield handle
    tmp.replace(path)


def write_pairs(
    path: str | Path, pairs: Iterable[PairRecord], attrs: dict | None = None, overwrite=False
) -> int:
    """Write pairs (a list or a generator) to a new pairs file; returns how many were written."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise DataError(f"{path} exists; pass overwrite=True to replace it")
    count = 0
    with _new_pairs_file(path, attrs) as handle:
        for index, pair in enumerate(pairs):
            _write_group(handle, pair, pair.name or f"pair_{index:07d}")
            count += 1
    return count


def concatenate_pairs(
    path: str | Path, sources: Sequence[str | Path], attrs: dict | None = None
) -> int:
    """Join pairs files (pair names must differ) into a new file; returns the pair count."""
    path = Path(path)
    if path.exists():
        raise DataError(f"{path} exists; remove it first")
    count = 0
    with _new_pairs_file(path, attrs) as handle:
        for source in sources:
            PairDataset(source).close()  # checks the format and version
            with h5py.File(source, "r") as inputs:
                for name in inputs:
                    if name in handle:
                        raise DataError(f"pair {name!r} of {source} is already in {path}")
                    inputs.copy(inputs[name], handle, name)
                    count += 1
    return count


def _write_group(handle: h5py.File, pair: PairRecord, name: str) -> None:
    pair.check()
    if name in handle:
        raise DataError(f"duplicate pair name {name!r}")
    group = handle.create_group(name)
    group.create_dataset("corr", data=np.asarray(pair.corr, dtype=np.float32))
    group.create_dataset("distances", data=np.asarray(pair.distances, dtype=np.float32))
    for key in ("E", "R", "t"):
        group.create_dataset(key, data=np.asarray(getattr(pair, key), dtype=np.float64))
    group.attrs["source"] = pair.source
    group.attrs["image1"] = pair.image1
    group.attrs["image2"] = pair.image2
    for key, value in pair.attrs.items():
        group.attrs[key] = value


def synthetic_records(num_pairs: int, options: SyntheticDatasetOptions, seed: int):
    """Pairs of :func:`write_synthetic`; pair i depends only on (seed, i)."""
    for index in range(num_pairs):
        pair, pair_options = random_training_pair(np.random.default_rng([seed, index]), options)
        yield PairRecord(
            pair.corr,
            pair.distances,
            pair.E,
            pair.R,
            pair.t,
            source="synthetic",
            attrs={"options": json.dumps(asdict(pair_options))},
        )


def write_synthetic(
    path: str | Path,
    num_pairs: int,
    options: SyntheticDatasetOptions | None = None,
    seed: int = 0,
    overwrite: bool = False,
) -> Path:
    """Fill a pairs file with ``num_pairs`` random scenes (deterministic given ``seed``)."""
    options = options or SyntheticDatasetOptions()
    generator = synthetic_generator_description(num_pairs, options, seed)
    write_pairs(
        path,
        synthetic_records(num_pairs, options, seed),
        attrs={"generator": generator},
        overwrite=overwrite,
    )
    return Path(path)


def synthetic_file(
    path: str | Path, num_pairs: int, options: SyntheticDatasetOptions, seed: int
) -> Path:
    """The pairs file of write_synthetic at ``path``: kept if it was made with these settings,
    made if missing, a DataError if it holds other settings."""
    path = Path(path)
    if not path.exists():
        return write_synthetic(path, num_pairs, options, seed)
    expected = synthetic_generator_description(num_pairs, options, seed)
    if read_file_attrs(path).get("generator") != expected:
        raise DataError(f"{path} was generated with other settings; remove it to regenerate")
    return path


def synthetic_generator_description(
    num_pairs: int, options: SyntheticDatasetOptions, seed: int
) -> str:
    """The JSON that write_synthetic stores as the file's ``generator`` attr."""
    return json.dumps({"num_pairs": num_pairs, "seed": seed, "options": asdict(options)})


def read_file_attrs(path: str | Path) -> dict:
    """Root attrs of a pairs file (format, version, generator, ...)."""
    with h5py.File(path, "r") as handle:
        return {key: _plain(value) for key, value in handle.attrs.items()}


def _plain(value):
    return value.decode() if isinstance(value, bytes) else value


@dataclass(frozen=True)
class PairSample:
    """One pair as tensors: corr [N, 4], distances [N], E, R [3, 3], t [3] (float32)."""

    index: int
    corr: torch.Tensor
    distances: torch.Tensor
    E: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor


class PairDataset(Dataset):
    """Read-only view of a pairs file. The HDF5 handle opens lazily in each process, so the
    dataset can go to DataLoader workers."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise DataError(f"pairs file not found: {self.path}")
        with h5py.File(self.path, "r") as handle:
            if _plain(handle.attrs.get("format")) != FORMAT:
                raise DataError(f"{self.path} is not a {FORMAT} file (no format attr)")
            if int(handle.attrs.get("version", -1)) != VERSION:
                raise DataError(f"{self.path}: unsupported version {handle.attrs.get('version')}")
            self.names = sorted(handle.keys())
            self.sizes = [handle[name]["corr"].shape[0] for name in self.names]
        self._handle: h5py.File | None = None
        self._pid: int | None = None

    def __len__(self) -> int:
        return len(self.names)

    def _file(self) -> h5py.File:
        if self._handle is None or self._pid != os.getpid():
            self._handle = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._handle

    def __getitem__(self, index: int) -> PairSample:
        group = self._file()[self.names[index]]
        return PairSample(
            index=index,
            corr=torch.from_numpy(group["corr"][()]),
            distances=torch.from_numpy(group["distances"][()]),
            E=torch.from_numpy(group["E"][()]).float(),
            R=torch.from_numpy(group["R"][()]).float(),
            t=torch.from_numpy(group["t"][()]).float(),
        )

    def attrs(self, index: int) -> dict:
        group = self._file()[self.names[index]]
        return {key: _plain(value) for key, value in group.attrs.items()}

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_handle"] = None  # h5py handles cannot be pickled; each worker opens its own
        return state

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None


@dataclass(frozen=True)
class PairBatch:
    """A padded batch: corr [B, N, 4], mask [B, N] bool, distances [B, N] (PAD_DISTANCE on
    padding), E and R [B, 3, 3], t [B, 3], index [B] (dataset indices)."""

    corr: torch.Tensor
    mask: torch.Tensor
    distances: torch.Tensor
    E: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    index: torch.Tensor

    def to(self, device: torch.device | str) -> PairBatch:
        return PairBatch(*(getattr(self, name).to(device) for name in self.__dataclass_fields__))


def subsample(sample: PairSample, max_correspondences: int, seed: int, epoch: int) -> PairSample:
    """Keep a random ``max_correspondences`` of a pair (all of them if it has fewer)."""
    n = len(sample.corr)
    if n <= max_correspondences:
        return sample
    rng = np.random.default_rng([seed, epoch, sample.index])
    keep = torch.from_numpy(np.sort(rng.choice(n, max_correspondences, replace=False)))
    return PairSample(
        sample.index, sample.corr[keep], sample.distances[keep], sample.E, sample.R, sample.t
    )


def collate_pairs(
    samples: Sequence[PairSample],
    max_correspondences: int | None = None,
    seed: int = 0,
    epoch: int = 0,
) -> PairBatch:
    """Pad pairs to the batch's largest N (after subsampling pairs above max_correspondences)."""
    if not samples:
        raise DataError("cannot collate an empty batch")
    if max_correspondences is not None:
        samples = [subsample(s, max_correspondences, seed, epoch) for s in samples]
    width = max(len(s.corr) for s in samples)
    corr = torch.zeros(len(samples), width, 4)
    mask = torch.zeros(len(samples), width, dtype=torch.bool)
    distances = torch.full((len(samples), width), PAD_DISTANCE)
    for row, sample in enumerate(samples):
        n = len(sample.corr)
        corr[row, :n] = sample.corr
        mask[row, :n] = True
        distances[row, :n] = sample.distances
    return PairBatch(
        corr=corr,
        mask=mask,
        distances=distances,
        E=torch.stack([s.E for s in samples]),
        R=torch.stack([s.R for s in samples]),
        t=torch.stack([s.t for s in samples]),
        index=torch.tensor([s.index for s in samples]),
    )

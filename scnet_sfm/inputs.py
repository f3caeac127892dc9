"""Pairs of a COLMAP database as model inputs: matched keypoints normalized through their cameras.

No torch here, so that data export and evaluation read pairs exactly as ``verify`` does without
loading the network.
"""

from __future__ import annotations

import functools
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import pycolmap

from .colmap import ColmapDatabase, DatabaseReader, ImagePair
from .two_view import normalize_keypoints

MIN_CORRESPONDENCES = 8  # the 8-point minimum: fewer matches cannot define a geometry
T = TypeVar("T")


@dataclass(frozen=True)
class PairInput:
    """One pair ready for scoring: normalized correspondences and the matches behind them."""

    pair: ImagePair
    corr: np.ndarray  # [M, 4] float32
    valid: np.ndarray  # [M] bool: both keypoints could be normalized
    keypoints1: np.ndarray  # [K1, 2] pixel keypoints of image 1 (all of them)
    keypoints2: np.ndarray  # [K2, 2]


class PairReader:
    """Reads pairs as model inputs: matched keypoints normalized through their cameras.

    ``db`` is a ``ColmapDatabase`` (the writing run) or a read-only ``DatabaseReader`` (a
    process that only computes results, such as a torchrun rank).
    """

    def __init__(self, db: ColmapDatabase | DatabaseReader, cache_size: int = 64):
        self.db = db
        # Pairs share images: read and normalize each image's keypoints once while in use.
        self.keypoints = functools.lru_cache(maxsize=cache_size)(self._read_keypoints)

    def camera(self, image_id: int) -> pycolmap.Camera:
        return self.db.camera_of(image_id)

    def _read_keypoints(self, image_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(pixel [K, 2], normalized [K, 2]) keypoints of one image."""
        pixels = self.db.keypoints(image_id)
        pixels.setflags(write=False)  # shared through the cache
        return pixels, normalize_keypoints(self.camera(image_id), pixels)

    def read(self, pair: ImagePair) -> PairInput:
        pixels1, normalized1 = self.keypoints(pair.image_id1)
        pixels2, normalized2 = self.keypoints(pair.image_id2)
        i1, i2 = pair.matches[:, 0], pair.matches[:, 1]
        corr = np.hstack([normalized1[i1], normalized2[i2]]).astype(np.float32)
        # cam_from_img gives NaN where a distortion model cannot be inverted: such a match can
        # only be an outlier, so it enters the model at the origin and is never kept.
        valid = np.isfinite(corr).all(axis=1)
        corr[~valid] = 0.0
        return PairInput(pair, corr, valid, pixels1, pixels2)


def batches(items: list, size: int) -> Iterator[list]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


def lookahead(items: Iterable[T], ahead: int) -> Iterator[T]:
    """The items of ``items`` in order, each yielded once the ``ahead`` after it are made: a
    generator upstream then works that far ahead of its consumer."""
    made: deque[T] = deque()
    for item in items:
        made.append(item)
        if len(made) > ahead:
            yield made.popleft()
    yield from made

"""SC-Net's logits on the raw matches as a pure classifier (no geometry): precision, recall and
F against the GT labels as the logit threshold moves (the paper's Fig. 4)."""

from __future__ import annotations

import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import colmap
from ..inputs import MIN_CORRESPONDENCES, PairReader, batches
from ..metrics import inlier_counts, mean_over_pairs, mean_pair_f_score, precision_recall
from .ground_truth import PairTruth

_NO_LOGITS = np.array(-np.inf)  # compares as no inlier against every threshold
SWEEP_THRESHOLDS = tuple(float(t) for t in np.linspace(-5.0, 5.0, 41))  # logits, step 0.25


@dataclass(frozen=True)
class ThresholdSweep:
    """Precision, recall and F of ``logit > threshold``, per threshold, averaged over the
    overlapping pairs; ``mean_pair_f_score`` is the mean of per-pair F, like ``PairScores``'."""

    thresholds: tuple[float, ...]
    precision: tuple[float, ...]
    recall: tuple[float, ...]
    mean_pair_f_score: tuple[float, ...]


def sweep_logit_threshold(
    truths: Mapping[int, PairTruth],
    logits: Mapping[int, np.ndarray],
    thresholds: Sequence[float] = SWEEP_THRESHOLDS,
) -> ThresholdSweep:
    """The paper's Fig. 4 curve. ``logits`` by raw pair id, aligned with the raw matches; a
    pair without logits (too few matches to score) predicts no inlier."""
    cut = np.asarray(thresholds, dtype=np.float64)[:, None]
    counts = [
        inlier_counts(logits.get(pair_id, _NO_LOGITS) > cut, truth.labels)  # [thresholds, 3]
        for pair_id, truth in truths.items()
        if truth.overlap
    ]
    precision, recall = precision_recall(np.reshape(counts, (-1, len(cut), 3)))
    return ThresholdSweep(
        tuple(float(t) for t in thresholds),
        tuple(mean_over_pairs(precision).tolist()),
        tuple(mean_over_pairs(recall).tolist()),
        tuple(mean_pair_f_score(precision, recall).tolist()),
    )


def score_raw_matches(
    raw_path: Path, weights: Path | None, device: str = "auto", batch_size: int = 16
) -> dict[int, np.ndarray]:
    """SC-Net logits of every raw pair with enough matches to score, by pair id.

    Works on a scratch copy, because pycolmap writes the header of every database it opens.
    """
    from ..device import resolve_device  # torch: only when there are logits to compute
    from ..verify.predict import load_model, predict_logits

    torch_device = resolve_device(device)
    model = load_model(weights, torch_device)
    logits = {}
    with tempfile.TemporaryDirectory(prefix="scnet-sfm-eval-") as scratch:
        copy = Path(scratch) / raw_path.name
        colmap.copy_database(raw_path, copy)
        with colmap.ColmapDatabase(copy) as db:
            reader = PairReader(db)
            pairs = [p for p in db.iter_pairs() if len(p.matches) >= MIN_CORRESPONDENCES]
            for chunk in batches(pairs, batch_size):
                inputs = [reader.read(pair) for pair in chunk]
                for item, pair_logits in zip(
                    inputs, predict_logits(model, inputs, torch_device), strict=True
                ):
                    logits[item.pair.pair_id] = np.where(item.valid, pair_logits, -np.inf)
    return logits

"""Pose and inlier metrics, one definition each; training's validation and ``evaluate`` share them.

Every value is a fraction in [0, 1] (``evaluate`` prints AUC and mAP in percent). Pose errors are
in degrees; an infinite error is a failed pose and counts in every denominator.

Two different F-scores are in use, and each function says which it computes:

- ``f_score_of_means``: F of the mean precision and the mean recall over pairs (training's
  validation F);
- ``mean_pair_f_score``: the mean over pairs of each pair's F (``evaluate``'s F, the one of the
  benchmark tables). F is concave, so this is never above the F of means, and far below it
  when pairs trade precision against recall: a pair with only precision and one with only
  recall score 0 here, 0.5 there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

MAP_BIN_DEG = 5.0  # OANet's histogram bin width: mAP thresholds are multiples of it


def pose_error(rotation_error: float, translation_error: float) -> float:
    """The error of a relative pose: the larger of its rotation and translation errors."""
    return max(rotation_error, translation_error)


def median_pose_error(errors: Sequence[float]) -> float:
    """Median of the pose errors; inf without any pair."""
    return float(np.median(errors)) if len(errors) else math.inf


def pose_auc(errors: Sequence[float], thresholds: Sequence[float]) -> list[float]:
    """Area under the recall-vs-error curve from 0 to each threshold, divided by the threshold
    (SuperGlue / ConvMatch's AUC@T). Recall at e is the fraction of pairs with error <= e."""
    errors = np.sort(np.asarray(errors, dtype=np.float64))
    if len(errors) == 0:
        return [0.0 for _ in thresholds]
    recall = np.concatenate([[0.0], np.arange(1, len(errors) + 1) / len(errors)])
    errors = np.concatenate([[0.0], errors])
    aucs = []
    for threshold in thresholds:
        last = int(np.searchsorted(errors, threshold))
        curve = np.concatenate([recall[:last], [recall[last - 1]]])
        edges = np.concatenate([errors[:last], [threshold]])
        area = np.sum(np.diff(edges) * (curve[1:] + curve[:-1]) / 2)  # the trapezoid rule
        aucs.append(float(area) / threshold)
    return aucs


def mean_average_precision(errors: Sequence[float], thresholds: Sequence[float]) -> list[float]:
    """OANet's mAP@T for each threshold T (a multiple of ``MAP_BIN_DEG``): the mean over the bin
    edges e = 5, 10, ..., T of the fraction of pairs with error < e. mAP@5 is the fraction
    below 5 degrees; mAP@20 a coarse area under the accuracy curve."""
    errors = np.asarray(errors, dtype=np.float64)
    if len(errors) == 0:
        return [0.0 for _ in thresholds]
    result = []
    for threshold in thresholds:
        edges = np.arange(MAP_BIN_DEG, threshold + 1e-9, MAP_BIN_DEG)
        result.append(float(np.mean([np.mean(errors < edge) for edge in edges])))
    return result


def inlier_counts(predicted: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """[..., 3] counts over the last axis of boolean arrays (broadcast together): correct
    (predicted and labelled), predicted and labelled inliers. One pair (M,), a padded batch
    (B, M) with padding False, or one pair under several thresholds (T, M)."""
    predicted, labels = np.broadcast_arrays(np.asarray(predicted, bool), np.asarray(labels, bool))
    return np.stack([(predicted & labels).sum(-1), predicted.sum(-1), labels.sum(-1)], axis=-1)


def precision_recall(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair precision (correct / predicted) and recall (correct / labelled) of
    ``inlier_counts`` rows; 0 where the pair predicts, or has, no inlier."""
    correct, predicted, labelled = np.moveaxis(np.asarray(counts, dtype=np.float64), -1, 0)
    return _ratio(correct, predicted), _ratio(correct, labelled)


def f_score(precision, recall):
    """2PR / (P + R), elementwise; 0 where P + R is 0."""
    precision, recall = np.asarray(precision, np.float64), np.asarray(recall, np.float64)
    scores = _ratio(2 * precision * recall, precision + recall)
    return float(scores) if scores.ndim == 0 else scores


def f_score_of_means(precision, recall):
    """F of the MEAN precision and the MEAN recall over pairs (training's validation F).
    Pairs run along the first axis; 0 without any pair."""
    return f_score(mean_over_pairs(precision), mean_over_pairs(recall))


def mean_pair_f_score(precision, recall):
    """MEAN over pairs of each pair's F (``evaluate``'s F). Pairs run along the first axis (a
    second axis may hold e.g. thresholds); 0 without any pair."""
    return mean_over_pairs(f_score(precision, recall))


def mean_over_pairs(values):
    """Mean along the first axis (the pairs); 0 without any pair."""
    values = np.asarray(values, dtype=np.float64)
    mean = values.mean(axis=0) if len(values) else np.zeros(values.shape[1:])
    return float(mean) if mean.ndim == 0 else mean


def _ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    numerator = np.asarray(numerator, dtype=np.float64)
    return np.divide(
        numerator, denominator, out=np.zeros_like(numerator), where=np.asarray(denominator) > 0
    )

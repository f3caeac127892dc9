"""The options of an evaluation; part of the predictions cache's fingerprint."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import EvaluationError
from ..metrics import MAP_BIN_DEG


@dataclass(frozen=True)
class EvaluateOptions:
    """Options of the evaluation.

    Attributes:
        label_threshold_px: Sampson distance (pixels) under the true pose below which a raw
            match is a ground-truth inlier (4: COLMAP's verification threshold).
        min_overlap: shared 3D points, or GT-inlier raw matches, that make a pair overlap
            (15: COLMAP's minimum inliers for a verified pair).
        pose_threshold_px: RANSAC threshold (pixels) of the essential matrix estimated on a
            method's inliers (1, about OANet's 1e-3 in normalized units at f = 1400).
        bad_precision: a verified pair with a lower inlier precision counts as a bad pair.
        auc_thresholds: AUC thresholds in degrees.
        map_thresholds: mAP thresholds in degrees, multiples of 5.
        random_seed: seed of the pose RANSAC, so that a re-evaluation gives the same numbers.
    """

    label_threshold_px: float = 4.0
    min_overlap: int = 15
    pose_threshold_px: float = 1.0
    bad_precision: float = 0.5
    auc_thresholds: tuple[float, ...] = (5.0, 10.0, 20.0)
    map_thresholds: tuple[float, ...] = (5.0, 20.0)
    random_seed: int = 0

    def __post_init__(self) -> None:
        if self.label_threshold_px <= 0 or self.pose_threshold_px <= 0:
            raise EvaluationError("label and pose thresholds must be > 0 pixels")
        if self.min_overlap < 1:
            raise EvaluationError(f"min_overlap must be >= 1, got {self.min_overlap}")
        if not 0 < self.bad_precision <= 1:
            raise EvaluationError(f"bad_precision must be in (0, 1], got {self.bad_precision}")
        if any(t <= 0 for t in self.auc_thresholds):
            raise EvaluationError(f"AUC thresholds must be > 0, got {self.auc_thresholds}")
        if any(t < MAP_BIN_DEG or t % MAP_BIN_DEG for t in self.map_thresholds):
            raise EvaluationError(
                f"mAP thresholds must be multiples of 5, got {self.map_thresholds}"
            )

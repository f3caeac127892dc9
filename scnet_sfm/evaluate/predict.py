"""What a method did on each pair, measured once against the ground truth, and its cache.

``predict_pairs`` reads the verified database's inliers and measures each raw pair: inliers,
correct inliers, pose errors. The rows go to a JSON cache whose fingerprint (input files' paths,
sizes and modification times, options) says whether it still describes the inputs, so that
evaluation scores from the cache (as glue-factory does) and a re-run measures nothing again.

Pose error: the relative pose comes from the method's inlier matches only (never the raw
matches): an essential matrix estimated by pycolmap's LO-RANSAC on those inliers with the
ground-truth cameras (a ``pose_threshold_px`` threshold, fixed seed; as OANet runs RANSAC on
its predicted inliers), decomposed with the cheirality check. A pair with no verified geometry,
fewer than 5 inliers, or no essential matrix has an infinite error.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap

from ..colmap import DatabaseReader
from ..epipolar import relative_pose_errors
from ..errors import EvaluationError
from ..metrics import pose_error, precision_recall
from ..two_view import rows_in
from .ground_truth import GroundTruth, PairTruth, _Labeler
from .options import EvaluateOptions

CACHE_VERSION = 1
PREDICTIONS_SUFFIX = ".scnet-eval.json"
_MIN_POSE_INLIERS = 5  # the five-point minimum of an essential matrix
_POSE_MIN_TRIALS, _POSE_MAX_TRIALS = 100, 10000  # RANSAC iterations of the pose from inliers


@dataclass(frozen=True)
class PairPrediction:
    """What one method did on one pair, as measured against the ground truth (one cache row).

    Attributes:
        image1, image2: image names (raw database order).
        num_matches: raw matches.
        num_true: raw matches labelled GT inliers.
        overlap: whether the pair has GT overlap.
        num_inliers: inliers of the verified geometry; 0 when the pair has none.
        num_correct: inliers labelled GT inliers.
        rotation_error: degrees; inf without a pose.
        translation_error: degrees (direction, sign ignored); inf without a pose.
    """

    image1: str
    image2: str
    num_matches: int
    num_true: int
    overlap: bool
    num_inliers: int
    num_correct: int
    rotation_error: float = math.inf
    translation_error: float = math.inf

    @property
    def verified(self) -> bool:
        return self.num_inliers > 0

    @property
    def pose_error(self) -> float:
        return pose_error(self.rotation_error, self.translation_error)

    @property
    def counts(self) -> np.ndarray:
        """[correct, predicted, labelled] inliers, the row ``metrics.inlier_counts`` counts."""
        return np.array([self.num_correct, self.num_inliers, self.num_true])

    @property
    def precision(self) -> float:
        return float(precision_recall(self.counts)[0])

    @property
    def recall(self) -> float:
        return float(precision_recall(self.counts)[1])


def predict_pairs(
    verified: DatabaseReader,
    raw: DatabaseReader,
    gt: GroundTruth,
    options: EvaluateOptions,
) -> list[PairPrediction]:
    """Measure every raw pair with ground truth: inliers, correct inliers, pose errors.

    Inliers are read from ``verified`` and mapped to ``raw`` by image name, so the two
    databases may number images differently, but they must hold the same keypoints.
    """
    _check_same_keypoints(verified, raw)
    labeler = _Labeler(raw, gt, options)
    inliers = _inliers_by_raw_pair(verified, raw)
    return [
        _predict_pair(pair_id, truth, inliers.get(pair_id), labeler)
        for pair_id, truth in sorted(labeler.truths().items())
    ]


def _predict_pair(
    pair_id: int, truth: PairTruth, inliers: np.ndarray | None, labeler: _Labeler
) -> PairPrediction:
    base = {
        "image1": truth.image1,
        "image2": truth.image2,
        "num_matches": len(truth.matches),
        "num_true": int(truth.labels.sum()),
        "overlap": truth.overlap,
    }
    if inliers is None or len(inliers) == 0:
        return PairPrediction(**base, num_inliers=0, num_correct=0)
    _check_inliers_are_raw(inliers, truth)
    image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
    correct = int(labeler.labels(image_id1, image_id2, inliers).sum())
    errors = _pose_errors(labeler, image_id1, image_id2, inliers)
    return PairPrediction(**base, num_inliers=len(inliers), num_correct=correct, **errors)


def _pose_errors(
    labeler: _Labeler, image_id1: int, image_id2: int, inliers: np.ndarray
) -> dict[str, float]:
    if len(inliers) < _MIN_POSE_INLIERS:
        return {}
    gt, options = labeler.gt, labeler.options
    name1, name2 = labeler.name(image_id1), labeler.name(image_id2)
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = options.pose_threshold_px
    ransac.random_seed = options.random_seed
    # The inliers are mostly right, so the adaptive stop comes early; pycolmap's default floor
    # of 1000 iterations would spend most of the evaluation on pairs that converged long before.
    ransac.min_num_trials = _POSE_MIN_TRIALS
    ransac.max_num_trials = _POSE_MAX_TRIALS
    estimate = pycolmap.estimate_essential_matrix(
        labeler.reader.keypoints(image_id1)[inliers[:, 0]],
        labeler.reader.keypoints(image_id2)[inliers[:, 1]],
        gt.views[name1].camera,
        gt.views[name2].camera,
        ransac,
    )
    if estimate is None:
        return {}
    rotation, translation = relative_pose_errors(
        estimate["cam2_from_cam1"].rotation.matrix(),
        estimate["cam2_from_cam1"].translation,
        *gt.relative_pose(name1, name2),
    )
    return {"rotation_error": rotation, "translation_error": translation}


def _check_same_keypoints(verified: DatabaseReader, raw: DatabaseReader) -> None:
    if verified.path.resolve() == raw.path.resolve():
        return
    raw_ids = {name: image_id for image_id, (name, _) in raw.images().items()}
    verified_counts, raw_counts = verified.num_keypoints(), raw.num_keypoints()
    for image_id, (name, _) in verified.images().items():
        raw_id = raw_ids.get(name)
        if raw_id is None or verified_counts.get(image_id) != raw_counts.get(raw_id):
            raise EvaluationError(
                f"image {name!r} has other keypoints in {verified.path} than in {raw.path}; "
                "evaluate a verified copy of the raw database"
            )


def _inliers_by_raw_pair(verified: DatabaseReader, raw: DatabaseReader) -> dict[int, np.ndarray]:
    """The verified database's inlier matches, keyed by raw pair id, in raw image order."""
    verified_names = {image_id: name for image_id, (name, _) in verified.images().items()}
    raw_ids = {name: image_id for image_id, (name, _) in raw.images().items()}
    result = {}
    for pair_id, inliers in verified.inlier_matches().items():
        id1, id2 = (raw_ids[verified_names[i]] for i in pycolmap.pair_id_to_image_pair(pair_id))
        result[pycolmap.image_pair_to_pair_id(id1, id2)] = (
            inliers if id1 < id2 else inliers[:, ::-1]
        )
    return result


def _check_inliers_are_raw(inliers: np.ndarray, truth: PairTruth) -> None:
    if not rows_in(inliers, truth.matches).all():
        raise EvaluationError(
            f"pair ({truth.image1}, {truth.image2}) has inliers that are not raw matches; "
            "evaluate a verified copy of the raw database"
        )


# --------------------------------------------------------------------------- cache


def write_predictions(path: Path, predictions: Sequence[PairPrediction], fingerprint: str) -> None:
    """Write the per-pair predictions as JSON (infinite errors as null), atomically."""
    rows = [
        {k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in asdict(p).items()}
        for p in predictions
    ]
    document = {"version": CACHE_VERSION, "fingerprint": fingerprint, "pairs": rows}
    partial = path.with_name(f"{path.name}.partial")
    try:
        partial.write_text(json.dumps(document, indent=1))
        partial.replace(path)
    except OSError as error:
        raise EvaluationError(
            f"cannot write the predictions cache {path} ({error.strerror}); "
            "choose another path (--predictions)"
        ) from error


def read_predictions(path: Path, fingerprint: str | None = None) -> list[PairPrediction] | None:
    """The cached predictions; None if the file is missing, unreadable, of another cache
    version, or (when ``fingerprint`` is given) made from other inputs or options."""
    try:
        document = json.loads(path.read_text())
        if document["version"] != CACHE_VERSION:
            return None
        if fingerprint is not None and document["fingerprint"] != fingerprint:
            return None
        return [_prediction_from_row(row) for row in document["pairs"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _prediction_from_row(row: dict) -> PairPrediction:
    errors = {
        k: math.inf if row[k] is None else row[k] for k in ("rotation_error", "translation_error")
    }
    return PairPrediction(**{**row, **errors})


def fingerprint(files: Sequence[Path], options: EvaluateOptions) -> str:
    """A digest of the input files (path, size, modification time, WAL included) and options."""
    stats = []
    for path in files:
        for candidate in (path, Path(f"{path}-wal")):
            if candidate.exists():
                stat = candidate.stat()
                stats.append([str(candidate.resolve()), stat.st_size, stat.st_mtime_ns])
    text = json.dumps({"files": stats, "options": asdict(options)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()

"""Evaluation of verified two-view geometries (and reconstructions) against ground truth.

``evaluate(verified, gt_path, ...) -> Evaluation`` is the ``scnet-sfm evaluate`` command:
``evaluate_database`` for the pair metrics, then optionally ``evaluate_reconstruction`` of a
sparse model, a logit-threshold sweep of SC-Net on the raw matches, and plots.
``evaluate_database`` runs in two stages, as glue-factory does: ``predict_pairs`` measures every
pair once and the per-pair predictions go to a JSON cache (``<verified>.scnet-eval.json`` by
default); ``score_pairs`` computes every metric from that cache only. A cache whose fingerprint
(input files' paths, sizes and modification times, options) still matches is reused.
Databases are only read, through ``colmap.open_read_only``.

Ground truth (``load_ground_truth``) is a COLMAP sparse model folder (binary or text) or a
``gt.json`` mapping image names to ``{"K", "R", "t", "width", "height"}`` with R, t
world-to-camera (x_cam = R x_world + t). K is used as given, in COLMAP's keypoint convention
(on fountain-P11's SIFT matches, shifting the principal point by 0.5 px changes the median
Sampson residual, about 0.1 px, by under 1 %).

Definitions (pose errors in degrees):
- GT label of a raw match: its Sampson distance to the true essential matrix, measured in
  normalized coordinates through the ground-truth cameras (undistorted), is below
  ``label_threshold_px`` converted to normalized units (``Camera.cam_from_img_threshold``,
  averaged over both cameras).
- GT overlap: the two images share at least ``min_overlap`` 3D points of a ground-truth model
  that has points; otherwise (gt.json, or a model without points) at least ``min_overlap`` raw
  matches carry a GT inlier label (so with gt.json the overlapping set depends on the raw
  matches, e.g. the matching variant, but never on the verification method). Pair metrics are
  over the overlapping pairs only.
- Pose error: max(rotation error, translation direction error). The relative pose comes from
  the method's inlier matches only (never the raw matches): an essential matrix estimated by
  pycolmap's LO-RANSAC on those inliers with the ground-truth cameras (a ``pose_threshold_px``
  threshold, 100 to 10000 iterations, fixed seed; as OANet runs RANSAC on its predicted
  inliers), decomposed with the cheirality check. Rotation error: angle of R_est^T R_gt.
  Translation error: angle between the translation directions, sign ignored, as in OANet and
  SuperGlue. A pair with
  no verified geometry, or fewer than 5 inliers, or no essential matrix, has an infinite error.
- AUC@T (SuperGlue / ConvMatch): area under the curve of recall (fraction of pairs with error
  <= e) against e from 0 to T, divided by T, in percent.
- mAP@T (OANet): mean over the bin edges e = 5, 10, ..., T degrees of the fraction of pairs
  with error < e, in percent (mAP@5 is the fraction below 5 degrees).
- Precision / recall / F-score (OANet): per pair, precision = correct inliers / inliers,
  recall = correct inliers / GT-inlier raw matches, F = 2PR / (P + R), each 0 where
  undefined (a pair without verified geometry scores 0); then averaged over the pairs.
- Bad pairs: pairs (with or without GT overlap) whose verified geometry has an inlier
  precision below ``bad_precision``: mostly wrong inliers, the pairs that break SfM.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pycolmap

from . import colmap
from .colmap import DatabaseReader
from .epipolar import relative_pose_errors, skew
from .errors import EvaluationError
from .two_view import rows_in, sampson_error

CACHE_VERSION = 1
SWEEP_THRESHOLDS = tuple(float(t) for t in np.linspace(-5.0, 5.0, 41))  # logits, step 0.25
PREDICTIONS_SUFFIX = ".scnet-eval.json"
_MIN_POSE_INLIERS = 5  # the five-point minimum of an essential matrix
_MAP_BIN_DEG = 5.0  # OANet's histogram bin width
_POSE_MIN_TRIALS, _POSE_MAX_TRIALS = 100, 10000  # RANSAC iterations of the pose from inliers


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
        if any(t < _MAP_BIN_DEG or t % _MAP_BIN_DEG for t in self.map_thresholds):
            raise EvaluationError(
                f"mAP thresholds must be multiples of 5, got {self.map_thresholds}"
            )


# --------------------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class GroundTruthView:
    """One image's ground truth.

    Attributes:
        camera: intrinsics (any COLMAP camera model; gt.json gives PINHOLE).
        cam_from_world: world-to-camera pose.
        point3D_ids: ids of the 3D points the image observes; None without points.
    """

    camera: pycolmap.Camera
    cam_from_world: pycolmap.Rigid3d
    point3D_ids: frozenset[int] | None = None


@dataclass(frozen=True)
class GroundTruth:
    """Ground-truth views by image name, and the files they were read from."""

    views: Mapping[str, GroundTruthView]
    files: tuple[Path, ...]

    def relative_pose(self, name1: str, name2: str) -> pycolmap.Rigid3d:
        """cam2_from_cam1 of two images."""
        return self.views[name2].cam_from_world * self.views[name1].cam_from_world.inverse()

    def shared_points(self, name1: str, name2: str) -> int | None:
        """3D points both images observe; None when the ground truth has no points."""
        points1, points2 = self.views[name1].point3D_ids, self.views[name2].point3D_ids
        return None if points1 is None or points2 is None else len(points1 & points2)


def load_ground_truth(path: str | Path) -> GroundTruth:
    """Read a COLMAP sparse model folder or a gt.json file (see the module docstring)."""
    path = Path(path)
    if path.is_dir():
        return _load_model_ground_truth(path)
    if path.is_file():
        return _load_json_ground_truth(path)
    raise EvaluationError(f"ground truth not found: {path} (a sparse model folder or gt.json)")


def _load_model_ground_truth(path: Path) -> GroundTruth:
    files = tuple(sorted(p for p in path.iterdir() if p.suffix in (".bin", ".txt")))
    if not {"cameras", "images"} <= {p.stem for p in files}:
        raise EvaluationError(
            f"{path} is not a COLMAP sparse model (needs cameras and images .bin or .txt)"
        )
    try:
        reconstruction = pycolmap.Reconstruction(path)
    except (RuntimeError, ValueError) as error:
        raise EvaluationError(f"cannot read the COLMAP model {path}: {error}") from error
    has_points = reconstruction.num_points3D() > 0
    views = {
        image.name: GroundTruthView(
            camera=reconstruction.cameras[image.camera_id],
            cam_from_world=image.cam_from_world(),
            point3D_ids=_observed_points(image) if has_points else None,
        )
        for image in reconstruction.images.values()
        if image.has_pose
    }
    if not views:
        raise EvaluationError(f"the COLMAP model {path} has no registered image")
    return GroundTruth(views, files)


def _observed_points(image: pycolmap.Image) -> frozenset[int]:
    return frozenset(p.point3D_id for p in image.points2D if p.has_point3D())


def _load_json_ground_truth(path: Path) -> GroundTruth:
    try:
        entries = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise EvaluationError(f"cannot read {path} as gt.json: {error}") from error
    if not isinstance(entries, dict) or not entries:
        raise EvaluationError(f"{path} must map image names to {{K, R, t, width, height}}")
    views = {name: _json_view(path, name, entry) for name, entry in entries.items()}
    return GroundTruth(views, (path,))


def _json_view(path: Path, name: str, entry: object) -> GroundTruthView:
    try:
        K = np.asarray(entry["K"], dtype=np.float64)
        R = np.asarray(entry["R"], dtype=np.float64)
        t = np.asarray(entry["t"], dtype=np.float64).reshape(3, 1)
        width, height = int(entry["width"]), int(entry["height"])
        if K.shape != (3, 3) or R.shape != (3, 3):
            raise ValueError("K and R must be 3 x 3")
    except (KeyError, TypeError, ValueError) as error:
        raise EvaluationError(
            f"{path}: entry {name!r} needs K (3x3), R (3x3), t (3), width, height ({error})"
        ) from error
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise EvaluationError(f"{path}: R of {name!r} is not a rotation matrix")
    camera = pycolmap.Camera(
        model="PINHOLE",
        width=width,
        height=height,
        params=np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]),
        has_prior_focal_length=True,
    )
    return GroundTruthView(camera, pycolmap.Rigid3d(np.hstack([R, t])))


# --------------------------------------------------------------------------- labels


@dataclass(frozen=True)
class PairTruth:
    """Ground truth of one raw pair.

    Attributes:
        image1, image2: image names in the stored order of the raw database.
        matches: (M, 2) raw matches, stored order.
        labels: (M,) bool, the GT inlier label of each raw match.
        overlap: whether the pair has ground-truth overlap.
    """

    image1: str
    image2: str
    matches: np.ndarray
    labels: np.ndarray
    overlap: bool


class _Labeler:
    """GT labels of matches between two images; normalized keypoints cached per image."""

    def __init__(self, reader: DatabaseReader, gt: GroundTruth, options: EvaluateOptions):
        self.reader = reader
        self.gt = gt
        self.options = options
        self._normalized: dict[str, np.ndarray] = {}
        self._names = {image_id: name for image_id, (name, _) in reader.images().items()}
        self._check_cameras()

    def _check_cameras(self) -> None:
        cameras = self.reader.cameras()
        for name, camera_id in self.reader.images().values():
            view = self.gt.views.get(name)
            camera = cameras[camera_id]
            if view and (view.camera.width, view.camera.height) != (camera.width, camera.height):
                raise EvaluationError(
                    f"image {name!r} is {camera.width}x{camera.height} in {self.reader.path} but "
                    f"{view.camera.width}x{view.camera.height} in the ground truth; extract "
                    "features from the images the ground truth describes"
                )

    def name(self, image_id: int) -> str:
        return self._names[image_id]

    def has_truth(self, image_id1: int, image_id2: int) -> bool:
        return self.name(image_id1) in self.gt.views and self.name(image_id2) in self.gt.views

    def normalized(self, image_id: int) -> np.ndarray:
        name = self.name(image_id)
        if name not in self._normalized:
            keypoints = self.reader.keypoints(image_id)
            camera = self.gt.views[name].camera
            self._normalized[name] = np.asarray(camera.cam_from_img(keypoints)).reshape(-1, 2)
        return self._normalized[name]

    def labels(self, image_id1: int, image_id2: int, matches: np.ndarray) -> np.ndarray:
        """(M,) bool: which matches agree with the true epipolar geometry."""
        name1, name2 = self.name(image_id1), self.name(image_id2)
        pose = self.gt.relative_pose(name1, name2)
        essential = skew(pose.translation) @ pose.rotation.matrix()
        x1 = self.normalized(image_id1)[matches[:, 0]]
        x2 = self.normalized(image_id2)[matches[:, 1]]
        with np.errstate(divide="ignore", invalid="ignore"):
            error = sampson_error(essential, x1, x2)
        threshold = np.mean(
            [
                self.gt.views[name].camera.cam_from_img_threshold(self.options.label_threshold_px)
                for name in (name1, name2)
            ]
        )
        return np.nan_to_num(error, nan=np.inf) < threshold**2

    def truth(self, pair_id: int, matches: np.ndarray) -> PairTruth:
        image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
        labels = self.labels(image_id1, image_id2, matches)
        name1, name2 = self.name(image_id1), self.name(image_id2)
        shared = self.gt.shared_points(name1, name2)
        support = int(labels.sum()) if shared is None else shared
        return PairTruth(name1, name2, matches, labels, support >= self.options.min_overlap)


def label_pairs(
    reader: DatabaseReader, gt: GroundTruth, options: EvaluateOptions
) -> dict[int, PairTruth]:
    """Ground truth of every raw pair whose two images the ground truth knows, by pair id."""
    return _label_all(_Labeler(reader, gt, options))


def _label_all(labeler: _Labeler) -> dict[int, PairTruth]:
    matches = labeler.reader.matches()
    truths = {
        pair_id: labeler.truth(pair_id, pair_matches)
        for pair_id, pair_matches in matches.items()
        if labeler.has_truth(*pycolmap.pair_id_to_image_pair(pair_id))
    }
    if matches and not truths:
        raise EvaluationError(
            f"no matched pair of {labeler.reader.path} has both images in the ground truth; "
            "do the image names match (e.g. a folder prefix)?"
        )
    return truths


# --------------------------------------------------------------------------- predictions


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
        return max(self.rotation_error, self.translation_error)

    @property
    def precision(self) -> float:
        return self.num_correct / self.num_inliers if self.num_inliers else 0.0

    @property
    def recall(self) -> float:
        return self.num_correct / self.num_true if self.num_true else 0.0

    @property
    def f_score(self) -> float:
        return _f_score(self.precision, self.recall)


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
    truths = _label_all(labeler)
    inliers = _inliers_by_raw_pair(verified, raw)
    return [
        _predict_pair(pair_id, truth, inliers.get(pair_id), labeler, gt, options)
        for pair_id, truth in sorted(truths.items())
    ]


def _predict_pair(
    pair_id: int,
    truth: PairTruth,
    inliers: np.ndarray | None,
    labeler: _Labeler,
    gt: GroundTruth,
    options: EvaluateOptions,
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
    errors = _pose_errors(labeler, gt, image_id1, image_id2, inliers, options)
    return PairPrediction(**base, num_inliers=len(inliers), num_correct=correct, **errors)


def _pose_errors(
    labeler: _Labeler,
    gt: GroundTruth,
    image_id1: int,
    image_id2: int,
    inliers: np.ndarray,
    options: EvaluateOptions,
) -> dict[str, float]:
    if len(inliers) < _MIN_POSE_INLIERS:
        return {}
    name1, name2 = labeler.name(image_id1), labeler.name(image_id2)
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = options.pose_threshold_px
    ransac.random_seed = options.random_seed
    # The inliers are mostly right, so the adaptive stop comes early; pycolmap's default floor
    # of 1000 iterations would cost 0.5 s per pair of a few thousand inliers.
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
    truth = gt.relative_pose(name1, name2)
    rotation, translation = relative_pose_errors(
        estimate["cam2_from_cam1"].rotation.matrix(),
        estimate["cam2_from_cam1"].translation,
        truth.rotation.matrix(),
        truth.translation,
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


# --------------------------------------------------------------------------- pair metrics


def pose_auc(errors: Sequence[float], thresholds: Sequence[float]) -> list[float]:
    """AUC of the recall-vs-error curve up to each threshold, normalized, in percent."""
    errors = np.sort(np.asarray(errors, dtype=np.float64))
    if len(errors) == 0:
        return [0.0 for _ in thresholds]
    recall = np.arange(1, len(errors) + 1) / len(errors)
    errors = np.concatenate([[0.0], errors])
    recall = np.concatenate([[0.0], recall])
    aucs = []
    for threshold in thresholds:
        last = int(np.searchsorted(errors, threshold))
        curve = np.concatenate([recall[:last], [recall[last - 1]]])
        edges = np.concatenate([errors[:last], [threshold]])
        area = np.sum(np.diff(edges) * (curve[1:] + curve[:-1]) / 2)  # the trapezoid rule
        aucs.append(100.0 * float(area) / threshold)
    return aucs


def mean_average_precision(errors: Sequence[float], thresholds: Sequence[float]) -> list[float]:
    """OANet's mAP@T: mean over e = 5, 10, ..., T of the fraction of errors < e, in percent."""
    errors = np.asarray(errors, dtype=np.float64)
    if len(errors) == 0:
        return [0.0 for _ in thresholds]
    result = []
    for threshold in thresholds:
        edges = np.arange(_MAP_BIN_DEG, threshold + 1e-9, _MAP_BIN_DEG)
        result.append(100.0 * float(np.mean([np.mean(errors < edge) for edge in edges])))
    return result


@dataclass(frozen=True)
class PairScores:
    """Pair metrics of one method (see the module docstring for the definitions).

    Attributes:
        pairs: raw pairs whose images have ground truth.
        overlap_pairs: of those, pairs with GT overlap (the pairs the metrics average over).
        verified_pairs: pairs (any overlap) with a verified geometry.
        auc: AUC@T in percent, by threshold.
        map: mAP@T in percent, by threshold.
        precision, recall, f_score: means over the overlapping pairs.
        bad_pairs: verified pairs whose inlier precision is below ``bad_precision``.
        median_pose_error: degrees, over the overlapping pairs (inf if most have none).
    """

    pairs: int
    overlap_pairs: int
    verified_pairs: int
    auc: dict[float, float]
    map: dict[float, float]
    precision: float
    recall: float
    f_score: float
    bad_pairs: int
    median_pose_error: float


def score_pairs(predictions: Sequence[PairPrediction], options: EvaluateOptions) -> PairScores:
    """Every pair metric, from the per-pair predictions only."""
    overlap = [p for p in predictions if p.overlap]
    errors = [p.pose_error for p in overlap]
    auc = pose_auc(errors, options.auc_thresholds)
    mean_ap = mean_average_precision(errors, options.map_thresholds)
    return PairScores(
        pairs=len(predictions),
        overlap_pairs=len(overlap),
        verified_pairs=sum(p.verified for p in predictions),
        auc=dict(zip(options.auc_thresholds, auc, strict=True)),
        map=dict(zip(options.map_thresholds, mean_ap, strict=True)),
        precision=_mean([p.precision for p in overlap]),
        recall=_mean([p.recall for p in overlap]),
        f_score=_mean([p.f_score for p in overlap]),
        bad_pairs=sum(p.verified and p.precision < options.bad_precision for p in predictions),
        median_pose_error=float(np.median(errors)) if errors else math.inf,
    )


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if values else 0.0


def _f_score(precision: float, recall: float) -> float:
    return 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0


# --------------------------------------------------------------------------- logit sweep


@dataclass(frozen=True)
class ThresholdSweep:
    """Precision, recall and F-score of ``logit > threshold`` (pure classification, no
    geometry), per threshold, averaged over the overlapping pairs like ``PairScores``."""

    thresholds: tuple[float, ...]
    precision: tuple[float, ...]
    recall: tuple[float, ...]
    f_score: tuple[float, ...]


def sweep_logit_threshold(
    truths: Mapping[int, PairTruth],
    logits: Mapping[int, np.ndarray],
    thresholds: Sequence[float] = SWEEP_THRESHOLDS,
) -> ThresholdSweep:
    """The paper's Fig. 4 curve. ``logits`` by raw pair id, aligned with the raw matches; a
    pair without logits (too few matches to score) predicts no inlier."""
    rows = []
    for pair_id, truth in truths.items():
        if not truth.overlap:
            continue
        pair_logits = logits.get(pair_id, np.full(len(truth.matches), -np.inf))
        rows.append([_classification_scores(pair_logits > t, truth.labels) for t in thresholds])
    means = np.mean(rows, axis=0) if rows else np.zeros((len(thresholds), 3))
    return ThresholdSweep(
        tuple(float(t) for t in thresholds), *(tuple(means[:, i].tolist()) for i in range(3))
    )


def _classification_scores(predicted: np.ndarray, labels: np.ndarray) -> tuple[float, float, float]:
    correct = int((predicted & labels).sum())
    precision = correct / predicted.sum() if predicted.any() else 0.0
    recall = correct / labels.sum() if labels.any() else 0.0
    return precision, recall, _f_score(precision, recall)


def score_raw_matches(
    raw_path: Path, weights: Path | None, device: str = "auto", batch_size: int = 16
) -> dict[int, np.ndarray]:
    """SC-Net logits of every raw pair with enough matches to score, by pair id.

    Works on a scratch copy, because pycolmap writes the header of every database it opens.
    """
    from .colmap import ColmapDatabase
    from .device import resolve_device
    from .inputs import MIN_CORRESPONDENCES, PairReader, batches
    from .verify.predict import load_model, predict_logits

    torch_device = resolve_device(device)
    model = load_model(weights, torch_device)
    logits = {}
    with tempfile.TemporaryDirectory(prefix="scnet-sfm-eval-") as scratch:
        copy = Path(scratch) / raw_path.name
        colmap.copy_database(raw_path, copy)
        with ColmapDatabase(copy) as db:
            reader = PairReader(db)
            pairs = [p for p in db.iter_pairs() if len(p.matches) >= MIN_CORRESPONDENCES]
            for chunk in batches(pairs, batch_size):
                inputs = [reader.read(pair) for pair in chunk]
                for item, pair_logits in zip(
                    inputs, predict_logits(model, inputs, torch_device), strict=True
                ):
                    logits[item.pair.pair_id] = np.where(item.valid, pair_logits, -np.inf)
    return logits


# --------------------------------------------------------------------------- reconstruction


@dataclass(frozen=True)
class ReconstructionScores:
    """A reconstruction against ground truth, after a similarity alignment of camera centres.

    Attributes:
        registered_images: registered images of the reconstruction.
        gt_images: images with ground truth.
        aligned_images: registered images with ground truth (those the errors are over).
        centre_error_median, centre_error_max: camera centre errors in ground-truth units;
            inf when fewer than 3 images can be aligned.
        rotation_error_median, rotation_error_max: camera rotation errors in degrees.
        mean_track_length: observations per 3D point.
        mean_reprojection_error: pixels.
        num_points3D: 3D points.
    """

    registered_images: int
    gt_images: int
    aligned_images: int
    centre_error_median: float
    centre_error_max: float
    rotation_error_median: float
    rotation_error_max: float
    mean_track_length: float
    mean_reprojection_error: float
    num_points3D: int


def align_to_ground_truth(
    reconstruction: pycolmap.Reconstruction, gt: GroundTruth
) -> tuple[pycolmap.Sim3d | None, list[str]]:
    """gt_from_reconstruction: least-squares Sim(3) (pycolmap.estimate_sim3d, Umeyama) of the
    registered camera centres onto the true ones; None when fewer than 3 images are common.
    Returns the transform and the names of the images it was estimated from."""
    images = {
        image.name: image
        for image in reconstruction.images.values()
        if image.has_pose and image.name in gt.views
    }
    names = sorted(images)
    if len(names) < 3:
        return None, names
    source = np.array([images[n].projection_center() for n in names])
    target = np.array([gt.views[n].cam_from_world.tgt_origin_in_src() for n in names])
    return pycolmap.estimate_sim3d(source, target), names


def evaluate_reconstruction(
    reconstruction: pycolmap.Reconstruction, gt: GroundTruth
) -> ReconstructionScores:
    """Registered images, centre / rotation errors after alignment, track length, reprojection."""
    gt_from_rec, names = align_to_ground_truth(reconstruction, gt)
    centre_errors, rotation_errors = [math.inf], [math.inf]
    if gt_from_rec is not None:
        by_name = {image.name: image for image in reconstruction.images.values()}
        aligned = [gt_from_rec.transform_camera_world(by_name[n].cam_from_world()) for n in names]
        truth = [gt.views[n].cam_from_world for n in names]
        centre_errors = [
            float(np.linalg.norm(a.tgt_origin_in_src() - t.tgt_origin_in_src()))
            for a, t in zip(aligned, truth, strict=True)
        ]
        rotation_errors = [
            math.degrees(a.rotation.angle_to(t.rotation))
            for a, t in zip(aligned, truth, strict=True)
        ]
    return ReconstructionScores(
        registered_images=reconstruction.num_reg_images(),
        gt_images=len(gt.views),
        aligned_images=len(names),
        centre_error_median=float(np.median(centre_errors)),
        centre_error_max=float(np.max(centre_errors)),
        rotation_error_median=float(np.median(rotation_errors)),
        rotation_error_max=float(np.max(rotation_errors)),
        mean_track_length=float(reconstruction.compute_mean_track_length()),
        mean_reprojection_error=float(reconstruction.compute_mean_reprojection_error()),
        num_points3D=reconstruction.num_points3D(),
    )


def read_model(path: str | Path) -> pycolmap.Reconstruction:
    """A reconstruction folder (binary or text), e.g. sparse/0."""
    path = Path(path)
    if not path.is_dir():
        raise EvaluationError(f"model folder not found: {path}")
    try:
        return pycolmap.Reconstruction(path)
    except (RuntimeError, ValueError) as error:
        raise EvaluationError(f"cannot read the COLMAP model {path}: {error}") from error


# --------------------------------------------------------------------------- plots


def plot_pose_curves(
    errors: Mapping[str, Sequence[float]], path: Path, max_error: float = 20.0
) -> Path:
    """Cumulative pose-error curves (fraction of pairs with error <= e), one per method."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(5, 4), layout="constrained")
    axes = figure.add_subplot()
    grid = np.linspace(0.0, max_error, 201)
    for method, method_errors in errors.items():
        values = np.asarray(method_errors, dtype=np.float64)
        fraction = [(values <= e).mean() if len(values) else 0.0 for e in grid]
        axes.plot(grid, fraction, label=method)
    axes.set(
        xlabel="pose error (degrees)", ylabel="fraction of pairs", xlim=(0, max_error), ylim=(0, 1)
    )
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small")
    figure.savefig(path, dpi=120)
    return path


def plot_threshold_sweeps(sweeps: Mapping[str, ThresholdSweep], path: Path) -> Path:
    """F-score (solid), precision and recall (faint) against the logit threshold (Fig. 4)."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(5, 4), layout="constrained")
    axes = figure.add_subplot()
    for name, sweep in sweeps.items():
        (line,) = axes.plot(sweep.thresholds, sweep.f_score, label=f"{name} F-score")
        axes.plot(sweep.thresholds, sweep.precision, "--", color=line.get_color(), alpha=0.5)
        axes.plot(sweep.thresholds, sweep.recall, ":", color=line.get_color(), alpha=0.5)
    axes.set(xlabel="logit threshold", ylabel="F-score (-- precision, : recall)", ylim=(0, 1))
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small")
    figure.savefig(path, dpi=120)
    return path


# --------------------------------------------------------------------------- entry point


@dataclass(frozen=True)
class Evaluation:
    """Everything an evaluation measured; ``to_dict`` is the ``--json`` output."""

    pairs: PairScores
    predictions: tuple[PairPrediction, ...]
    predictions_path: Path
    reconstruction: ReconstructionScores | None = None
    sweep: ThresholdSweep | None = None
    plots: tuple[Path, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict:
        return to_json(
            {
                "pairs": asdict(self.pairs),
                "reconstruction": asdict(self.reconstruction) if self.reconstruction else None,
                "sweep": asdict(self.sweep) if self.sweep else None,
                "predictions": str(self.predictions_path),
                "plots": [str(p) for p in self.plots],
            }
        )

    def summary(self) -> str:
        s = self.pairs
        lines = [
            f"pairs: {s.overlap_pairs} with GT overlap of {s.pairs}; {s.verified_pairs} verified, "
            f"{s.bad_pairs} bad (inliers mostly wrong)",
            "pose AUC "
            + ", ".join(f"@{t:g}: {v:.1f}" for t, v in s.auc.items())
            + "; mAP "
            + ", ".join(f"@{t:g}: {v:.1f}" for t, v in s.map.items())
            + f"; median error {s.median_pose_error:.2f} deg",
            f"inliers: precision {s.precision:.3f}, recall {s.recall:.3f}, F {s.f_score:.3f}",
        ]
        if self.reconstruction:
            r = self.reconstruction
            lines.append(
                f"model: {r.registered_images} registered ({r.aligned_images} of {r.gt_images} "
                f"with GT), centre error median {r.centre_error_median:.4g} max "
                f"{r.centre_error_max:.4g}, rotation median {r.rotation_error_median:.3f} deg, "
                f"track {r.mean_track_length:.2f}, reprojection {r.mean_reprojection_error:.3f} px"
            )
        if self.sweep:
            best = int(np.argmax(self.sweep.f_score))
            lines.append(
                f"SC-Net logit sweep: best F {self.sweep.f_score[best]:.3f} at logit > "
                f"{self.sweep.thresholds[best]:g}"
            )
        lines.append(f"predictions: {self.predictions_path}")
        lines += [f"plot: {p}" for p in self.plots]
        return "\n".join(lines)


def evaluate_database(
    verified_path: str | Path,
    gt: GroundTruth,
    *,
    raw_path: str | Path | None = None,
    options: EvaluateOptions | None = None,
    predictions_path: str | Path | None = None,
) -> Evaluation:
    """Pair metrics of a verified database (see the module docstring).

    Args:
        verified_path: database with the two-view geometries to evaluate.
        gt: ground truth (``load_ground_truth``).
        raw_path: database holding the raw matches; default ``verified_path`` itself (COLMAP
            and scnet-sfm keep the raw matches next to the geometries).
        options: evaluation options.
        predictions_path: per-pair cache; default ``<verified_path>.scnet-eval.json``.
    """
    options = options or EvaluateOptions()
    verified_path = Path(verified_path)
    raw_path = Path(raw_path) if raw_path is not None else verified_path
    cache = Path(predictions_path or f"{verified_path}{PREDICTIONS_SUFFIX}")
    key = fingerprint([verified_path, raw_path, *gt.files], options)
    predictions = read_predictions(cache, key)
    if predictions is None:
        with _open_pair(verified_path, raw_path) as (verified, raw):
            write_predictions(cache, predict_pairs(verified, raw, gt, options), key)
        predictions = read_predictions(cache, key)
    return Evaluation(score_pairs(predictions, options), tuple(predictions), cache)


@contextlib.contextmanager
def _open_pair(
    verified_path: Path, raw_path: Path
) -> Iterator[tuple[DatabaseReader, DatabaseReader]]:
    with colmap.open_read_only(verified_path) as verified:
        if raw_path.resolve() == verified_path.resolve():
            yield verified, verified
            return
        with colmap.open_read_only(raw_path) as raw:
            yield verified, raw


def to_json(value):
    """A JSON-ready copy: infinite and NaN floats become null, float keys strings."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k) if isinstance(k, float) else k: to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_json(v) for v in value]
    return value


def evaluate(
    verified_path: str | Path,
    gt_path: str | Path,
    *,
    raw_path: str | Path | None = None,
    model_path: str | Path | None = None,
    plots_dir: str | Path | None = None,
    weights: Path | None = None,
    device: str = "auto",
    options: EvaluateOptions | None = None,
    predictions_path: str | Path | None = None,
) -> Evaluation:
    """What ``scnet-sfm evaluate`` does: pair metrics, then optionally the reconstruction at
    ``model_path``, the logit-threshold sweep of SC-Net ``weights`` on the raw matches, and
    plots (pose-error curve; the sweep when there is one) into ``plots_dir``."""
    options = options or EvaluateOptions()
    gt = load_ground_truth(gt_path)
    evaluation = evaluate_database(
        verified_path, gt, raw_path=raw_path, options=options, predictions_path=predictions_path
    )
    if model_path is not None:
        evaluation = replace(
            evaluation, reconstruction=evaluate_reconstruction(read_model(model_path), gt)
        )
    if weights is not None:
        raw = Path(raw_path or verified_path)
        with colmap.open_read_only(raw) as reader:
            truths = label_pairs(reader, gt, options)
        logits = score_raw_matches(raw, weights, device)
        evaluation = replace(evaluation, sweep=sweep_logit_threshold(truths, logits))
    if plots_dir is not None:
        evaluation = replace(
            evaluation, plots=_plot(evaluation, Path(verified_path).stem, Path(plots_dir))
        )
    return evaluation


def _plot(evaluation: Evaluation, method: str, plots_dir: Path) -> tuple[Path, ...]:
    plots_dir.mkdir(parents=True, exist_ok=True)
    errors = [p.pose_error for p in evaluation.predictions if p.overlap]
    plots = [plot_pose_curves({method: errors}, plots_dir / "pose_error_curves.png")]
    if evaluation.sweep is not None:
        plots.append(
            plot_threshold_sweeps(
                {method: evaluation.sweep}, plots_dir / "f_score_vs_threshold.png"
            )
        )
    return tuple(plots)

"""Evaluation of verified two-view geometries (and reconstructions) against ground truth.

``evaluate(verified, gt_path, ...) -> Evaluation`` is the ``scnet-sfm evaluate`` command:
``evaluate_database`` for the pair metrics, then optionally ``evaluate_reconstruction`` of a
sparse model, a logit-threshold sweep of SC-Net on the raw matches, and plots.
``evaluate_database`` runs in two stages, as glue-factory does: ``predict_pairs`` measures every
pair once into a JSON cache (``<verified>.scnet-eval.json`` by default), and
``score_predictions`` computes every metric from that cache only. Databases are only read,
through ``colmap.open_read_only``.

- ``ground_truth``: ``load_ground_truth`` (a sparse model or gt.json) and the GT labels;
- ``predict``: ``predict_pairs`` and the predictions cache;
- ``sweep``: SC-Net's logits on the raw matches against the logit threshold;
- ``reconstruction``: a sparse model against the ground truth;
- ``plots``: the figures.

Definitions (pose errors in degrees; the formulas are in ``scnet_sfm.metrics``):
- GT label of a raw match: its Sampson distance to the true essential matrix, measured in
  normalized coordinates through the ground-truth cameras (undistorted), is below
  ``label_threshold_px`` converted to normalized units (``Camera.cam_from_img_threshold``,
  averaged over both cameras).
- GT overlap: the two images share at least ``min_overlap`` 3D points of a ground-truth model
  that has points; otherwise (gt.json, or a model without points) at least ``min_overlap`` raw
  matches carry a GT inlier label (so with gt.json the overlapping set depends on the raw
  matches, e.g. the matching variant, but never on the verification method). Pair metrics are
  over the overlapping pairs only.
- Pose error: max(rotation error, translation direction error) of the pose estimated from the
  method's inliers (``predict``). Rotation error: angle of R_est^T R_gt. Translation error:
  angle between the translation directions, sign ignored, as in OANet and SuperGlue.
- AUC@T (SuperGlue / ConvMatch) and mAP@T (OANet), in percent.
- Precision / recall / F (OANet): per pair, precision = correct inliers / inliers,
  recall = correct inliers / GT-inlier raw matches, F = 2PR / (P + R), each 0 where
  undefined (a pair without verified geometry scores 0); each averaged over the pairs, so
  ``mean_pair_f_score`` is a mean of per-pair F, not the F of the mean precision and recall
  that training's validation reports.
- Bad pairs: pairs (with or without GT overlap) whose verified geometry has an inlier
  precision below ``bad_precision``: mostly wrong inliers, the pairs that break SfM.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import colmap
from ..colmap import DatabaseReader
from ..errors import EvaluationError
from ..metrics import (
    mean_average_precision,
    mean_over_pairs,
    mean_pair_f_score,
    median_pose_error,
    pose_auc,
    precision_recall,
)
from .ground_truth import GroundTruth, GroundTruthView, PairTruth, label_pairs, load_ground_truth
from .options import EvaluateOptions
from .plots import plot_pose_curves, plot_threshold_sweeps
from .predict import (
    CACHE_VERSION,
    PREDICTIONS_SUFFIX,
    PairPrediction,
    fingerprint,
    predict_pairs,
    read_predictions,
    write_predictions,
)
from .reconstruction import ReconstructionScores, align_to_ground_truth, evaluate_reconstruction
from .sweep import SWEEP_THRESHOLDS, ThresholdSweep, score_raw_matches, sweep_logit_threshold

__all__ = [
    "CACHE_VERSION",
    "PREDICTIONS_SUFFIX",
    "SWEEP_THRESHOLDS",
    "EvaluateOptions",
    "Evaluation",
    "EvaluationError",
    "GroundTruth",
    "GroundTruthView",
    "PairPrediction",
    "PairScores",
    "PairTruth",
    "ReconstructionScores",
    "ThresholdSweep",
    "align_to_ground_truth",
    "evaluate",
    "evaluate_database",
    "evaluate_reconstruction",
    "fingerprint",
    "label_pairs",
    "load_ground_truth",
    "plot_pose_curves",
    "plot_threshold_sweeps",
    "predict_pairs",
    "read_predictions",
    "score_predictions",
    "score_raw_matches",
    "sweep_logit_threshold",
    "to_json",
    "write_predictions",
]


@dataclass(frozen=True)
class PairScores:
    """Pair metrics of one method (see the package docstring for the definitions).

    Attributes:
        pairs: raw pairs whose images have ground truth.
        overlap_pairs: of those, pairs with GT overlap (the pairs the metrics average over).
        verified_pairs: pairs (any overlap) with a verified geometry.
        auc: AUC@T in percent, by threshold.
        map: mAP@T in percent, by threshold.
        precision, recall: means of the per-pair values over the overlapping pairs.
        mean_pair_f_score: mean of the per-pair F over the overlapping pairs (not the F of
            the mean precision and recall).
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
    mean_pair_f_score: float
    bad_pairs: int
    median_pose_error: float


def score_predictions(
    predictions: Sequence[PairPrediction], options: EvaluateOptions
) -> PairScores:
    """Every pair metric, from the per-pair predictions only."""
    overlap = [p for p in predictions if p.overlap]
    errors = [p.pose_error for p in overlap]
    precision, recall = precision_recall(np.reshape([p.counts for p in overlap], (-1, 3)))
    return PairScores(
        pairs=len(predictions),
        overlap_pairs=len(overlap),
        verified_pairs=sum(p.verified for p in predictions),
        auc=_percent(options.auc_thresholds, pose_auc(errors, options.auc_thresholds)),
        map=_percent(
            options.map_thresholds, mean_average_precision(errors, options.map_thresholds)
        ),
        precision=mean_over_pairs(precision),
        recall=mean_over_pairs(recall),
        mean_pair_f_score=mean_pair_f_score(precision, recall),
        bad_pairs=sum(p.verified and p.precision < options.bad_precision for p in predictions),
        median_pose_error=median_pose_error(errors),
    )


def _percent(thresholds: Sequence[float], fractions: Sequence[float]) -> dict[float, float]:
    return {t: 100.0 * value for t, value in zip(thresholds, fractions, strict=True)}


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
            f"inliers (means over pairs): precision {s.precision:.3f}, recall {s.recall:.3f}, "
            f"per-pair F {s.mean_pair_f_score:.3f}",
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
            best = int(np.argmax(self.sweep.mean_pair_f_score))
            lines.append(
                f"SC-Net logit sweep: best mean per-pair F {self.sweep.mean_pair_f_score[best]:.3f}"
                f" at logit > {self.sweep.thresholds[best]:g}"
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
    """Pair metrics of a verified database, predicted once and scored from the cache.

    Args:
        verified_path: database with the two-view geometries to evaluate.
        gt: ground truth (``load_ground_truth``).
        raw_path: database holding the raw matches; default ``verified_path`` itself (COLMAP
            and scnet-sfm keep the raw matches next to the geometries).
        options: evaluation options.
        predictions_path: per-pair cache; default ``<verified_path>.scnet-eval.json``. A cache
            whose fingerprint still matches the inputs and options is reused.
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
    return Evaluation(score_predictions(predictions, options), tuple(predictions), cache)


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
            evaluation, reconstruction=evaluate_reconstruction(colmap.read_model(model_path), gt)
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

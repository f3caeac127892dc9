"""Validation of SC-Net on the held-apart split, every ``val_interval`` steps and at the end.

- precision, recall: per pair, of ``logits > 0`` against the labels ``distance < 1e-4``
  (a pair with no predicted or no true inlier counts 0), averaged over pairs;
  ``f_score_of_means`` is the F of those two averages (``metrics.f_score_of_means``), not the
  mean of per-pair F that ``scnet_sfm.evaluate`` reports.
- pose (OANet's protocol): the model's weighted 8-point E, decomposed by ``cv2.recoverPose``
  on the correspondences with ``logits > 0`` (fewer than 5 is a failure: 180 and 90 degrees);
  the error is ``metrics.pose_error`` of ``epipolar.relative_pose_errors``. ``map5`` to
  ``map20`` are OANet's mAP (``metrics.mean_average_precision``) at 5, 10, 15 and 20 degrees.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader

from ..data.dataset import PairBatch, PairDataset
from ..epipolar import relative_pose_errors
from ..metrics import (
    f_score_of_means,
    inlier_counts,
    mean_average_precision,
    mean_over_pairs,
    median_pose_error,
    pose_error,
    precision_recall,
)
from ..model.loss import scnet_loss
from ..model.scnet import SCNet
from ..model.weights import load_weights
from .checkpoints import metrics_row
from .config import TrainConfig
from .data import val_loader
from .runtime import Runtime, autocast_for, start_runtime, stop_runtime

POSE_THRESHOLDS_DEG = (5, 10, 15, 20)
_MIN_POSE_INLIERS = 5  # the five-point minimum of an essential matrix
_FAILED_POSE = (180.0, 90.0)  # the largest rotation and translation errors: wrong at any T


@torch.no_grad()
def validate(model: SCNet, loader: DataLoader, runtime: Runtime, config: TrainConfig, step: int):
    """Validation loss, precision / recall / F and pose mAP (see the module docstring)."""
    model.eval()
    loss_config = config.loss_config()
    counts, errors, losses, weights = [], [], [], []
    for batch in loader:
        batch = batch.to(runtime.device)
        with autocast_for(runtime, config):
            outputs = model(batch.corr, batch.mask)
        loss, _ = scnet_loss(outputs, batch.distances, batch.E, batch.mask, step, loss_config)
        losses.append(loss.item())
        weights.append(len(batch.corr))
        predicted = ((outputs["logits"] > 0) & batch.mask).cpu().numpy()
        labels = ((batch.distances < loss_config.inlier_threshold) & batch.mask).cpu().numpy()
        counts.append(inlier_counts(predicted, labels))
        errors.extend(batch_pose_errors(outputs["E"], predicted, batch))
    model.train()
    return summarize(np.concatenate(counts), errors, np.average(losses, weights=weights))


def batch_pose_errors(essentials: torch.Tensor, predicted: np.ndarray, batch: PairBatch):
    """``metrics.pose_error`` of each pair of a batch, from the model's E and its inliers."""
    essentials = essentials.double().cpu().numpy()
    corr, mask = batch.corr.cpu().numpy(), batch.mask.cpu().numpy()
    rotations, translations = batch.R.double().cpu().numpy(), batch.t.double().cpu().numpy()
    result = []
    for i in range(len(corr)):
        real = mask[i]
        errors = pose_errors(
            essentials[i], corr[i][real], predicted[i][real], rotations[i], translations[i]
        )
        result.append(pose_error(*errors))
    return result


def pose_errors(essential, corr, inliers, rotation, translation) -> tuple[float, float]:
    """(rotation, translation) errors in degrees of the pose recovered from E on the inliers."""
    if inliers.sum() < _MIN_POSE_INLIERS:
        return _FAILED_POSE
    points1 = np.ascontiguousarray(corr[inliers, :2], dtype=np.float64)
    points2 = np.ascontiguousarray(corr[inliers, 2:], dtype=np.float64)
    _, estimate_r, estimate_t, _ = cv2.recoverPose(essential.astype(np.float64), points1, points2)
    return relative_pose_errors(estimate_r, estimate_t, rotation, translation)


def summarize(counts: np.ndarray, errors, loss: float) -> dict:
    """A validation's scores from its per-pair inlier counts and pose errors."""
    precision, recall = precision_recall(counts)
    maps = mean_average_precision(errors, POSE_THRESHOLDS_DEG)
    return {
        "val_loss": float(loss),
        "precision": mean_over_pairs(precision),
        "recall": mean_over_pairs(recall),
        "f_score_of_means": f_score_of_means(precision, recall),
        **{f"map{t}": value for t, value in zip(POSE_THRESHOLDS_DEG, maps, strict=True)},
        "median_pose_error_deg": median_pose_error(errors),
    }


def validate_weights(config: TrainConfig, weights: str | Path) -> dict:
    """Validation metrics of a weights file on ``config.data.val`` (a pairs file), as a run
    reports them: e.g. the initial weights of a fine-tuning run, drawn at step 0."""
    runtime = start_runtime(config)
    try:
        model = load_weights(weights, runtime.device)
        loader = val_loader(PairDataset(config.data.val), config.val_batch_size)
        return validate(model, loader, runtime, config, step=0)
    finally:
        stop_runtime(runtime)


def format_scores(row: dict) -> str:
    """The validation scores of a metrics row, on one line."""
    return (
        f"val loss {row['val_loss']:.4f}, P {row['precision']:.3f} R {row['recall']:.3f} "
        f"F of means {row['f_score_of_means']:.3f}, "
        f"mAP@5 {row['map5']:.3f} mAP@20 {row['map20']:.3f}"
    )


def plot_training_curves(metrics: Path, initial: dict, path: Path, val_label: str) -> Path:
    """Training and validation loss, validation P / R / F and pose mAP against the step, from a
    run's metrics.jsonl (``initial``: the starting weights' validation, drawn at step 0)."""
    from matplotlib.figure import Figure

    lines = Path(metrics).read_text().splitlines()
    rows = [{"step": 0, **initial}] + [metrics_row(line) for line in lines]
    steps = [row["step"] for row in rows]
    figure = Figure(figsize=(10, 4), layout="constrained")
    loss, scores = figure.subplots(1, 2)
    trained = [row for row in rows if "train_loss" in row]
    loss.plot([r["step"] for r in trained], [r["train_loss"] for r in trained], label="train")
    loss.plot(steps, [row["val_loss"] for row in rows], "o-", label=f"val ({val_label})")
    loss.set(xlabel="step", ylabel="loss")
    for key in ("precision", "recall", "f_score_of_means", "map5", "map20"):
        scores.plot(steps, [row[key] for row in rows], "o-", label=key)
    scores.set(xlabel="step", ylabel=f"validation ({val_label})", ylim=(0, 1))
    for axes in (loss, scores):
        axes.grid(alpha=0.3)
        axes.legend(fontsize="small")
    figure.savefig(path, dpi=120)
    return Path(path)

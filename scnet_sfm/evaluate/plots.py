"""Figures of an evaluation (matplotlib, imported only when one is drawn)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .sweep import ThresholdSweep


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
    """Mean per-pair F (solid), precision and recall (faint) against the logit threshold."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(5, 4), layout="constrained")
    axes = figure.add_subplot()
    for name, sweep in sweeps.items():
        (line,) = axes.plot(sweep.thresholds, sweep.mean_pair_f_score, label=f"{name} F-score")
        axes.plot(sweep.thresholds, sweep.precision, "--", color=line.get_color(), alpha=0.5)
        axes.plot(sweep.thresholds, sweep.recall, ":", color=line.get_color(), alpha=0.5)
    axes.set(
        xlabel="logit threshold",
        ylabel="mean per-pair F-score (-- precision, : recall)",
        ylim=(0, 1),
    )
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small")
    figure.savefig(path, dpi=120)
    return path

"""The verifiers scnet-sfm is measured against, behind one interface, and the measurement every
benchmark repeats for each method: verify a fresh copy of a raw database, evaluate it, map it,
tabulate it.

Every baseline is a :data:`Baseline`, ``baseline(database, geometry, num_threads)``: it writes
the two-view geometries of every matched pair of the database in place, with the estimation
options that ``verify`` uses. :data:`BASELINES` names them:

- ``colmap``: pycolmap's ``geometric_verification``;
- ``colmap+chance``: the same, then ``verify``'s chance-consensus test on every geometry (what
  that test alone gives COLMAP, apart from SC-Net);
- ``magsac-F`` / ``magsac-E``: OpenCV's USAC MAGSAC++ on the fundamental matrix (pixels) / the
  essential matrix (keypoints normalized through the database's cameras), same threshold.

A benchmark binds them (and ``scnet-sfm verify`` through :func:`scnet_verifier`) to one
:data:`Verifier` per method, ``verifier(database)``, and hands each to
:func:`verify_and_evaluate`.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from . import colmap
from . import evaluate as ev
from .colmap import ColmapDatabase
from .errors import ConfigError, DatabaseError, MappingError
from .match import MatchingOptions, match_features
from .reconstruct import ReconstructOptions, reconstruct
from .two_view import GeometryOptions, explained_by_chance, normalize_keypoints
from .verify import VerifyOptions, VerifyRun, verify_database

Baseline = Callable[[Path, GeometryOptions, int], None]
"""Verifies a database in place: ``baseline(database, geometry, num_threads)``."""

Verifier = Callable[[Path], object]
"""One method bound to its options: ``verifier(database)`` verifies it in place."""

_CONFIG = pycolmap.TwoViewGeometryConfiguration


# --------------------------------------------------------------------------- baselines


def colmap_verification(
    path: str | os.PathLike[str], geometry: GeometryOptions, num_threads: int
) -> None:
    """COLMAP's own geometric verification of every matched pair, with the estimation options
    ``verify`` uses (``GeometryOptions.to_pycolmap()``)."""
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = num_threads
    pycolmap.geometric_verification(
        Path(path), verifier_options=verifier, two_view_geometry_options=geometry.to_pycolmap()
    )


def colmap_with_chance_test(
    path: str | os.PathLike[str], geometry: GeometryOptions, num_threads: int
) -> None:
    """COLMAP's verification, then every pair whose geometry chance explains is rejected, with
    ``verify``'s default ``max_chance_probability``."""
    colmap_verification(path, geometry, num_threads)
    max_probability = VerifyOptions().max_chance_probability
    with ColmapDatabase(path) as db:
        rejected = []
        for pair in db.iter_pairs():
            found = db.geometry(pair.image_id1, pair.image_id2)
            if found is None or len(found.inlier_matches) == 0:
                continue
            if explained_by_chance(
                found,
                len(pair.matches),
                db.camera_of(pair.image_id1),
                db.camera_of(pair.image_id2),
                geometry.max_error_px,
                max_probability,
            ):
                rejected.append((pair.image_id1, pair.image_id2, None))
        db.write_geometries(rejected)


def magsac(
    path: str | os.PathLike[str], geometry: GeometryOptions, num_threads: int, *, model: str
) -> None:
    """OpenCV USAC MAGSAC++ on every pair, ``model`` "F" (fundamental matrix, pixels) or "E"
    (essential matrix, normalized keypoints); a pair with fewer than ``min_num_inliers``
    inliers is rejected."""
    if model not in ("F", "E"):
        raise ConfigError(f"MAGSAC model must be F or E, got {model!r}")
    cv2.setNumThreads(num_threads)
    with ColmapDatabase(path) as db:
        items = [
            (pair.image_id1, pair.image_id2, _magsac_geometry(db, pair, geometry, model))
            for pair in db.iter_pairs()
        ]
        db.write_geometries(items)


def _magsac_geometry(
    db: ColmapDatabase, pair: colmap.ImagePair, geometry: GeometryOptions, model: str
) -> pycolmap.TwoViewGeometry | None:
    if len(pair.matches) < geometry.min_num_inliers:
        return None
    camera1, camera2 = db.camera_of(pair.image_id1), db.camera_of(pair.image_id2)
    x1 = db.keypoints(pair.image_id1)[pair.matches[:, 0]]
    x2 = db.keypoints(pair.image_id2)[pair.matches[:, 1]]
    cv2.setRNGSeed(geometry.random_seed)
    if model == "F":
        matrix, mask = cv2.findFundamentalMat(
            x1,
            x2,
            cv2.USAC_MAGSAC,
            geometry.max_error_px,
            geometry.confidence,
            geometry.max_num_trials,
        )
    else:
        threshold = np.mean(
            [c.cam_from_img_threshold(geometry.max_error_px) for c in (camera1, camera2)]
        )
        matrix, mask = cv2.findEssentialMat(
            normalize_keypoints(camera1, x1),
            normalize_keypoints(camera2, x2),
            np.eye(3),
            cv2.USAC_MAGSAC,
            geometry.confidence,
            threshold,
            geometry.max_num_trials,
        )
    if matrix is None or matrix.shape != (3, 3) or mask.sum() < geometry.min_num_inliers:
        return None
    result = pycolmap.TwoViewGeometry()
    result.inlier_matches = pair.matches[mask.ravel().astype(bool)]
    if model == "E" and camera1.has_prior_focal_length and camera2.has_prior_focal_length:
        result.config, result.E = _CONFIG.CALIBRATED, matrix
    else:
        result.config = _CONFIG.UNCALIBRATED
        result.F = matrix if model == "F" else _fundamental(matrix, camera1, camera2)
    return result


def _fundamental(
    essential: np.ndarray, camera1: pycolmap.Camera, camera2: pycolmap.Camera
) -> np.ndarray:
    """F = K2^-T E K1^-1 (the cameras' pinhole part; exact while distortion is unknown)."""
    inverse1 = np.linalg.inv(camera1.calibration_matrix())
    inverse2 = np.linalg.inv(camera2.calibration_matrix())
    return inverse2.T @ essential @ inverse1


BASELINES: dict[str, Baseline] = {
    "colmap": colmap_verification,
    "colmap+chance": colmap_with_chance_test,
    "magsac-F": functools.partial(magsac, model="F"),
    "magsac-E": functools.partial(magsac, model="E"),
}


def baseline_verifiers(geometry: GeometryOptions, num_threads: int) -> dict[str, Verifier]:
    """Every baseline bound to the same estimation options, by name."""
    return {
        name: functools.partial(baseline, geometry=geometry, num_threads=num_threads)
        for name, baseline in BASELINES.items()
    }


def scnet_verifier(options: VerifyOptions, run: VerifyRun) -> Verifier:
    """``scnet-sfm verify`` (``verify_database``) as a method of a benchmark."""
    return functools.partial(verify_database, options=options, run=run)


# --------------------------------------------------------------------------- raw databases


def build_once(path: Path, make: Callable[[Path], None]) -> Path:
    """``make(partial)`` a database under a temporary name, then move it to ``path``, so that
    a killed run never keeps half of one; an existing ``path`` is kept as it is."""
    if not path.exists():
        partial = path.with_name(f"{path.name}.partial")
        partial.unlink(missing_ok=True)
        make(partial)
        partial.replace(path)
    return path


def matched_copy(features: Path, path: Path, matching: MatchingOptions) -> None:
    """A copy of the extracted ``features`` database at ``path`` with raw matches
    (``match_features``, no verification)."""
    colmap.copy_database(features, path)
    match_features(path, matching, progress=False)


# --------------------------------------------------------------------------- one method


@dataclass(frozen=True)
class MethodRun:
    """What one method made of a fresh copy of a raw database.

    Attributes:
        verify_seconds: verification wall time (reading and writing the database included).
        evaluation: the verified copy against the ground truth.
        reconstruction: its largest model against the ground truth; None where it was not
            mapped or no model was made (``no_model`` says why).
        map_seconds: mapping wall time (0 where it was not mapped).
    """

    verify_seconds: float
    evaluation: ev.Evaluation
    reconstruction: ev.ReconstructionScores | None = None
    map_seconds: float = 0.0
    no_model: str = ""

    def row(self, scene: str, variant: str, method: str, seed: int) -> MethodResult:
        return MethodResult(
            scene,
            variant,
            method,
            seed,
            self.verify_seconds,
            self.evaluation.pairs,
            self.reconstruction,
            self.map_seconds,
        )


def verify_and_evaluate(
    verify: Verifier,
    raw: Path,
    copy: Path,
    gt: ev.GroundTruth,
    *,
    image_dir: Path | None = None,
    mapping: ReconstructOptions | None = None,
) -> MethodRun:
    """Verify a fresh copy of ``raw`` at ``copy`` (nothing of an earlier run kept: journal,
    evaluation cache) and evaluate it against ``gt``; with ``image_dir``, also map it into
    ``<copy stem>-sparse`` beside it (:func:`map_largest`) and score the model."""
    copy.parent.mkdir(parents=True, exist_ok=True)
    colmap.fresh_copy(raw, copy)
    start = time.perf_counter()
    verify(copy)
    seconds = time.perf_counter() - start
    evaluation = ev.evaluate_database(copy, gt, raw_path=raw)
    if image_dir is None:
        return MethodRun(seconds, evaluation)
    output_dir = copy.with_name(f"{copy.stem}-sparse")
    mapped = map_largest(copy, image_dir, output_dir, mapping or ReconstructOptions())
    if mapped.reconstruction is None:
        return MethodRun(seconds, evaluation, None, mapped.seconds, mapped.reason)
    scores = ev.evaluate_reconstruction(mapped.reconstruction, gt)
    return MethodRun(seconds, evaluation, scores, mapped.seconds)


@dataclass(frozen=True)
class MappedModel:
    """The largest model ``reconstruct`` made of a verified database (None: no model, and
    ``reason`` says why) and the seconds mapping took."""

    reconstruction: pycolmap.Reconstruction | None
    seconds: float
    reason: str = ""


def map_largest(
    database: Path, image_dir: Path, output_dir: Path, options: ReconstructOptions
) -> MappedModel:
    """Map a verified database anew (``reconstruct``, existing models replaced) and keep the
    model with the most registered images. A method that verifies too few pairs to map gets
    no model rather than stopping the benchmark: that is one of its results."""
    start = time.perf_counter()
    try:
        report = reconstruct(
            database, image_dir, output_dir, options, overwrite=True, progress=False
        )
    except (DatabaseError, MappingError) as error:
        return MappedModel(None, time.perf_counter() - start, str(error))
    seconds = time.perf_counter() - start
    largest = max(report.models, key=lambda model: model.registered_images)
    return MappedModel(colmap.read_model(largest.path), seconds)


# --------------------------------------------------------------------------- tables


@dataclass(frozen=True)
class MethodResult:
    """One (scene, matching variant, method, seed) row of a benchmark table.

    Attributes:
        verify_seconds: verification wall time.
        pairs: the pair metrics of the verified copy.
        reconstruction: its largest model against the ground truth; None where it was not
            mapped or no model was made.
        map_seconds: mapping wall time (0 where it was not mapped).
    """

    scene: str
    variant: str
    method: str
    seed: int
    verify_seconds: float
    pairs: ev.PairScores
    reconstruction: ev.ReconstructionScores | None = None
    map_seconds: float = 0.0


def _auc(threshold: float) -> Callable[[MethodResult], str]:
    return lambda row: f"{row.pairs.auc[threshold]:.1f}"


def _map(threshold: float) -> Callable[[MethodResult], str]:
    return lambda row: f"{row.pairs.map[threshold]:.1f}"


def _model(cell: Callable[[ev.ReconstructionScores], str]) -> Callable[[MethodResult], str]:
    return lambda row: "-" if row.reconstruction is None else cell(row.reconstruction)


def _registered(row: MethodResult) -> str:
    r = row.reconstruction
    return "0" if r is None else f"{r.registered_images}/{r.gt_images}"


# Cells by column name; each benchmark picks its columns, so that a metric reads the same in
# every table. F is the mean over pairs of each pair's F-score (``PairScores``).
COLUMNS: dict[str, Callable[[MethodResult], str]] = {
    "scene": lambda row: row.scene,
    "matching": lambda row: row.variant,
    "method": lambda row: row.method,
    "seed": lambda row: str(row.seed),
    "pairs (GT overlap)": lambda row: f"{row.pairs.pairs} ({row.pairs.overlap_pairs})",
    "verified": lambda row: str(row.pairs.verified_pairs),
    "bad": lambda row: str(row.pairs.bad_pairs),
    "AUC@5": _auc(5.0),
    "AUC@10": _auc(10.0),
    "AUC@20": _auc(20.0),
    "mAP@5": _map(5.0),
    "mAP@20": _map(20.0),
    "P": lambda row: f"{row.pairs.precision:.3f}",
    "R": lambda row: f"{row.pairs.recall:.3f}",
    "F": lambda row: f"{row.pairs.mean_pair_f_score:.3f}",
    "verify s": lambda row: f"{row.verify_seconds:.1f}",
    "registered": _registered,
    "centre err med / max": _model(
        lambda r: f"{r.centre_error_median:.3g} / {r.centre_error_max:.3g}"
    ),
    "rot err med (deg)": _model(lambda r: f"{r.rotation_error_median:.2f}"),
    "track": _model(lambda r: f"{r.mean_track_length:.2f}"),
    "reproj px": _model(lambda r: f"{r.mean_reprojection_error:.2f}"),
    "map s": lambda row: f"{row.map_seconds:.1f}",
}


def _markdown(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def table_row(row: MethodResult, columns: Sequence[str]) -> str:
    """One markdown table line of ``row`` with the named :data:`COLUMNS`."""
    unknown = [name for name in columns if name not in COLUMNS]
    if unknown:
        raise ConfigError(f"unknown table columns {unknown}; known: {list(COLUMNS)}")
    return _markdown([COLUMNS[name](row) for name in columns])


def table(rows: Sequence[MethodResult], columns: Sequence[str]) -> str:
    """A markdown table of ``rows`` with the named :data:`COLUMNS`."""
    lines = [_markdown(columns), "|" + "---|" * len(columns)]
    return "\n".join(lines + [table_row(row, columns) for row in rows])


def method_summary(rows: Sequence[MethodResult]) -> str:
    """Per method, in order of appearance: AUC@5 and F averaged over its rows (every scene,
    variant and seed) and its bad pairs summed, as a markdown table."""
    lines = ["| method | mean AUC@5 | mean F | bad pairs |", "|---|---|---|---|"]
    for method in dict.fromkeys(row.method for row in rows):
        own = [row for row in rows if row.method == method]
        auc, f_score = _mean_auc5_and_f(own)
        bad = sum(row.pairs.bad_pairs for row in own)
        lines.append(f"| {method} | {auc:.2f} | {f_score:.3f} | {bad} |")
    return "\n".join(lines)


def gap_summary(rows: Sequence[MethodResult], reference: str = "colmap") -> str:
    """Per matching variant and method: its AUC@5 and F (in points) averaged over its rows
    less ``reference``'s averaged over the same variant's rows, as a markdown table. Every
    method must have the same scenes and seeds as the reference, or the means would differ
    in what they average."""
    lines = [
        f"| matching | method | AUC@5 - {reference} | F - {reference} (points) |",
        "|---|---|---|---|",
    ]
    for variant in dict.fromkeys(row.variant for row in rows):
        own = [row for row in rows if row.variant == variant]
        base_auc, base_f = _mean_auc5_and_f([row for row in own if row.method == reference])
        for method in dict.fromkeys(row.method for row in own if row.method != reference):
            auc, f_score = _mean_auc5_and_f([row for row in own if row.method == method])
            gaps = f"{auc - base_auc:+.2f} | {100 * (f_score - base_f):+.2f}"
            lines.append(f"| {variant} | {method} | {gaps} |")
    return "\n".join(lines)


def _mean_auc5_and_f(rows: Sequence[MethodResult]) -> tuple[float, float]:
    auc = sum(row.pairs.auc[5.0] for row in rows) / len(rows)
    return auc, sum(row.pairs.mean_pair_f_score for row in rows) / len(rows)


def section_markers(name: str) -> tuple[str, str]:
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def replace_section(path: Path, name: str, text: str) -> None:
    """Put ``text`` between the ``name`` markers of a markdown file (docs/benchmarks.md),
    keeping everything around them."""
    start_marker, end_marker = section_markers(name)
    content = path.read_text()
    start, end = content.find(start_marker), content.find(end_marker)
    if start < 0 or end < start:
        raise ConfigError(f"{path} has no {start_marker} ... {end_marker} section")
    path.write_text(f"{content[: start + len(start_marker)]}\n{text}\n{content[end:]}")

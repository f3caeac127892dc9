"""Benchmark verification methods on Strecha-style scenes: pair metrics, SfM, wall times.

    nice -n 10 python pipelines/benchmark_strecha.py /work/shared/data/strecha \
        --output outputs/benchmark_strecha.md --readme README.md

Every scene folder holds ``images/`` and ``gt.json`` (see ``scnet_sfm.evaluate``). Per scene,
SIFT features are extracted once (pycolmap, one shared camera) and matched exhaustively with
geometric verification skipped, in two variants: ``ratio`` (COLMAP's default matching: ratio
test 0.8, cross check) and ``mnn`` (mutual nearest neighbours, no ratio test). These raw
databases are cached under ``--work``. A copy of each is then verified by every method:

- ``colmap``: pycolmap ``geometric_verification`` (scnet-sfm's GeometryOptions: 4 px, 15 inliers);
- ``colmap+chance``: the same, then ``verify``'s chance-consensus test on every geometry (what
  that test alone gives COLMAP, apart from SC-Net);
- ``magsac-F`` / ``magsac-E``: OpenCV USAC MAGSAC++ on the fundamental matrix (pixels) / the
  essential matrix (keypoints normalized through the database's cameras), same threshold;
- ``scnet-hybrid`` / ``scnet-threshold``: ``scnet_sfm.verify.verify_database`` in each inlier
  mode (skipped, with a message, when there are no weights).

Each verified copy is evaluated with ``scnet_sfm.evaluate`` and reconstructed with pycolmap
incremental mapping (the largest model is scored). Verification times include reading and
writing the database; SC-Net runs on ``--device``. One table, one run: raw databases are the
only thing reused. Outputs: the markdown table (``--output``, and the README section between
the benchmark markers with ``--readme``), ``<work>/results.json`` (every metric),
``<work>/plots/`` (pose-error curves per scene and variant; SC-Net's F-score against the logit
threshold per scene), and per-pair caches beside the verified copies in ``<work>/runs/``.
"""

import json
import shutil
import time
import zlib  # noqa: F401  (before pycolmap; see scnet_sfm/__init__.py)
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import click
import cv2
import numpy as np
import pycolmap

from scnet_sfm import baselines, colmap
from scnet_sfm import evaluate as ev
from scnet_sfm.colmap import ColmapDatabase
from scnet_sfm.device import DEVICES, resolve_device
from scnet_sfm.errors import WeightsError
from scnet_sfm.model.weights import default_weights_path
from scnet_sfm.two_view import GeometryOptions, explained_by_chance, normalize_keypoints
from scnet_sfm.verify import VerifyOptions, verify_database

VARIANTS = {"ratio": 0.8, "mnn": 1.0}  # SIFT max_ratio; 1.0 turns the ratio test off
README_START = "<!-- benchmark_strecha:start -->"
README_END = "<!-- benchmark_strecha:end -->"
_CONFIG = pycolmap.TwoViewGeometryConfiguration


@dataclass(frozen=True)
class BenchmarkOptions:
    """Settings shared by every scene.

    Attributes:
        work: cache of raw databases and the run's verified copies, models and plots.
        weights: SC-Net weights; None: no SC-Net methods.
        device: SC-Net device (auto, cpu, cuda).
        num_threads: threads for pycolmap and OpenCV.
        geometry: estimation options of every method (COLMAP's defaults, fixed seed).
    """

    work: Path
    weights: Path | None
    device: str = "auto"
    num_threads: int = 2
    geometry: GeometryOptions = field(default_factory=GeometryOptions)


@dataclass(frozen=True)
class MethodResult:
    """One (scene, matching variant, method) row of the table."""

    scene: str
    variant: str
    method: str
    verify_seconds: float
    map_seconds: float
    pairs: ev.PairScores
    reconstruction: ev.ReconstructionScores | None


# --------------------------------------------------------------------------- raw databases


def raw_databases(scene: Path, options: BenchmarkOptions) -> dict[str, Path]:
    """The cached raw-match database of each variant, built when missing."""
    cache = options.work / "raw" / scene.name
    cache.mkdir(parents=True, exist_ok=True)
    features = cache / "features.db"
    if not features.exists():
        _build(features, lambda path: _extract(path, scene / "images", options))
    databases = {}
    for variant, max_ratio in VARIANTS.items():
        databases[variant] = cache / f"{variant}.db"
        if not databases[variant].exists():
            _build(databases[variant], lambda p, r=max_ratio: _match(features, p, r, options))
    return databases


def _build(path: Path, make: Callable[[Path], None]) -> None:
    """Make a database under a temporary name, so that a killed run never caches half of one."""
    partial = path.with_name(f"{path.name}.partial")
    partial.unlink(missing_ok=True)
    make(partial)
    partial.replace(path)


def _extract(path: Path, images: Path, options: BenchmarkOptions) -> None:
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.num_threads
    pycolmap.extract_features(
        path,
        images,
        camera_mode=pycolmap.CameraMode.SINGLE,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )


def _match(features: Path, path: Path, max_ratio: float, options: BenchmarkOptions) -> None:
    colmap.copy_database(features, path)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    matching.skip_geometric_verification = True
    matching.sift.max_ratio = max_ratio
    matching.sift.cross_check = True
    pycolmap.match_exhaustive(path, matching_options=matching, device=pycolmap.Device.cpu)


# --------------------------------------------------------------------------- methods


def verify_colmap_with_chance_test(path: Path, options: BenchmarkOptions) -> None:
    """COLMAP's verification, then the pairs whose geometry chance explains are rejected."""
    baselines.colmap_verification(path, options.geometry.to_pycolmap(), options.num_threads)
    with ColmapDatabase(path) as db:
        rejected = []
        for pair in db.iter_pairs():
            geometry = db.geometry(pair.image_id1, pair.image_id2)
            if geometry is None or len(geometry.inlier_matches) == 0:
                continue
            if explained_by_chance(
                geometry,
                len(pair.matches),
                db.camera_of(pair.image_id1),
                db.camera_of(pair.image_id2),
                options.geometry.max_error_px,
                VerifyOptions().max_chance_probability,
            ):
                rejected.append((pair.image_id1, pair.image_id2, None))
        db.write_geometries(rejected)


def verify_magsac(path: Path, options: BenchmarkOptions, model: str) -> None:
    """OpenCV USAC MAGSAC++ on every pair; geometries written through colmap."""
    cv2.setNumThreads(options.num_threads)
    with ColmapDatabase(path) as db:
        items = [
            (pair.image_id1, pair.image_id2, _magsac_geometry(db, pair, options.geometry, model))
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


def verify_scnet(path: Path, options: BenchmarkOptions, mode: str, logits: dict | None) -> None:
    """scnet-sfm verify; with ``logits``, also collect each pair's logits (for the sweep)."""

    def keep_logits(item, pair_logits, _geometry) -> None:
        logits[item.pair.pair_id] = np.where(item.valid, pair_logits, -np.inf)

    verify_options = VerifyOptions(
        weights=options.weights,
        device=options.device,
        mode=mode,
        geometry=options.geometry,
        backup=False,
        progress=False,
    )
    verify_database(path, verify_options, on_pair=keep_logits if logits is not None else None)


# --------------------------------------------------------------------------- one scene


def methods(options: BenchmarkOptions, logits: dict) -> dict[str, Callable[[Path], None]]:
    """Verifiers by name; the SC-Net ones only with weights (the hybrid run keeps logits)."""
    table = {
        "colmap": lambda p: baselines.colmap_verification(
            p, options.geometry.to_pycolmap(), options.num_threads
        ),
        "colmap+chance": lambda p: verify_colmap_with_chance_test(p, options),
        "magsac-F": lambda p: verify_magsac(p, options, "F"),
        "magsac-E": lambda p: verify_magsac(p, options, "E"),
    }
    if options.weights is not None:
        table["scnet-hybrid"] = lambda p: verify_scnet(p, options, "hybrid", logits)
        table["scnet-threshold"] = lambda p: verify_scnet(p, options, "threshold", None)
    return table


def run_method(
    scene: Path,
    gt: ev.GroundTruth,
    variant: str,
    raw: Path,
    name: str,
    verify: Callable[[Path], None],
    options: BenchmarkOptions,
) -> tuple[MethodResult, list[float]]:
    """Verify a fresh copy of the raw database, evaluate it, map it. Returns the row and the
    pose errors of the overlapping pairs (for the curves)."""
    run = options.work / "runs" / scene.name / variant
    run.mkdir(parents=True, exist_ok=True)
    database = run / f"{name}.db"
    colmap.fresh_copy(raw, database)
    start = time.perf_counter()
    verify(database)
    verify_seconds = time.perf_counter() - start
    evaluation = ev.evaluate_database(database, gt, raw_path=raw)
    start = time.perf_counter()
    reconstruction = reconstruct(database, scene / "images", run / f"{name}-sparse", options)
    map_seconds = time.perf_counter() - start
    scores = ev.evaluate_reconstruction(reconstruction, gt) if reconstruction else None
    row = MethodResult(
        scene.name, variant, name, verify_seconds, map_seconds, evaluation.pairs, scores
    )
    errors = [p.pose_error for p in evaluation.predictions if p.overlap]
    return row, errors


def reconstruct(
    database: Path, images: Path, output: Path, options: BenchmarkOptions
) -> pycolmap.Reconstruction | None:
    """pycolmap incremental mapping; the model with the most registered images, or None."""
    shutil.rmtree(output, ignore_errors=True)
    output.mkdir(parents=True)
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = options.num_threads
    mapping.random_seed = 0
    mapping.extract_colors = False
    models = pycolmap.incremental_mapping(database, images, output, mapping)
    return max(models.values(), key=lambda r: r.num_reg_images(), default=None)


def run_scene(scene: Path, options: BenchmarkOptions) -> tuple[list[MethodResult], float]:
    """Every method on every variant of one scene; returns the rows and the seconds spent
    building raw databases (0 when all were cached)."""
    rows = []
    sweeps = {}
    gt = ev.load_ground_truth(scene / "gt.json")
    start = time.perf_counter()
    databases = raw_databases(scene, options)
    raw_seconds = time.perf_counter() - start
    for variant, raw in databases.items():
        logits: dict = {}
        curves = {}
        for name, verify in methods(options, logits).items():
            row, curves[name] = run_method(scene, gt, variant, raw, name, verify, options)
            click.echo(f"{scene.name} {variant} {name}: {_short(row)}", err=True)
            rows.append(row)
        plots = options.work / "plots"
        plots.mkdir(parents=True, exist_ok=True)
        ev.plot_pose_curves(curves, plots / f"{scene.name}-{variant}-pose.png")
        if logits:
            with colmap.open_read_only(raw) as reader:
                truths = ev.label_pairs(reader, gt, ev.EvaluateOptions())
            sweeps[variant] = ev.sweep_logit_threshold(truths, logits)
    if sweeps:
        ev.plot_threshold_sweeps(sweeps, options.work / "plots" / f"{scene.name}-fscore.png")
    return rows, raw_seconds


def _short(row: MethodResult) -> str:
    auc = "/".join(f"{v:.1f}" for v in row.pairs.auc.values())
    registered = row.reconstruction.registered_images if row.reconstruction else 0
    return f"AUC {auc}, F {row.pairs.f_score:.3f}, {registered} registered"


# --------------------------------------------------------------------------- table


COLUMNS = (
    "scene",
    "matching",
    "method",
    "pairs (GT overlap)",
    "verified",
    "bad",
    "AUC@5",
    "AUC@10",
    "AUC@20",
    "mAP@5",
    "mAP@20",
    "P",
    "R",
    "F",
    "verify s",
    "registered",
    "centre err med / max",
    "rot err med (deg)",
    "track",
    "reproj px",
    "map s",
)


def table(rows: list[MethodResult], header: str) -> str:
    lines = [header, "", "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(_cells(row)) + " |" for row in rows]
    return "\n".join(lines)


def _cells(row: MethodResult) -> list[str]:
    p = row.pairs
    cells = [row.scene, row.variant, row.method, f"{p.pairs} ({p.overlap_pairs})"]
    cells += [str(p.verified_pairs), str(p.bad_pairs)]
    cells += [f"{v:.1f}" for v in (*p.auc.values(), *p.map.values())]
    cells += [
        f"{p.precision:.3f}",
        f"{p.recall:.3f}",
        f"{p.f_score:.3f}",
        f"{row.verify_seconds:.1f}",
    ]
    r = row.reconstruction
    if r is None:
        cells += ["0", "-", "-", "-", "-"]
    else:
        cells += [
            f"{r.registered_images}/{r.gt_images}",
            f"{r.centre_error_median:.3g} / {r.centre_error_max:.3g}",
            f"{r.rotation_error_median:.2f}",
            f"{r.mean_track_length:.2f}",
            f"{r.mean_reprojection_error:.2f}",
        ]
    return [*cells, f"{row.map_seconds:.1f}"]


def replace_readme_table(readme: Path, text: str) -> None:
    """Put ``text`` between the benchmark markers of the README."""
    content = readme.read_text()
    start, end = content.find(README_START), content.find(README_END)
    if start < 0 or end < start:
        raise click.ClickException(f"{readme} has no {README_START} ... {README_END} section")
    readme.write_text(content[: start + len(README_START)] + "\n" + text + "\n" + content[end:])


# --------------------------------------------------------------------------- main


def resolve_weights(weights: Path | None) -> Path | None:
    path = weights or default_weights_path()
    if path is None:
        click.echo(
            "no SC-Net weights: this build ships none yet (pass --weights FILE); "
            "skipping the scnet-sfm verify methods",
            err=True,
        )
    elif not path.is_file():
        raise click.ClickException(f"weights file not found: {path}")
    return path


@click.command()
@click.argument("root", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option(
    "--work",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("outputs/benchmark_strecha"),
    show_default=True,
    help="raw-database cache, verified copies, models, plots",
)
@click.option(
    "--weights",
    type=click.Path(dir_okay=False, path_type=Path),
    help="SC-Net weights (default: the shipped ones)",
)
@click.option("--device", type=click.Choice(DEVICES), default="auto")
@click.option("--threads", default=2, show_default=True, help="pycolmap / OpenCV threads")
@click.option("--scene", "scenes", multiple=True, help="only these scene folders (repeatable)")
@click.option(
    "--seed",
    default=0,
    show_default=True,
    help="RANSAC seed of every method (hard pairs are a lottery: compare over seeds)",
)
@click.option(
    "--output",
    type=click.Path(dir_okay=False, path_type=Path),
    default=Path("outputs/benchmark_strecha.md"),
    show_default=True,
)
@click.option(
    "--readme",
    type=click.Path(dir_okay=False, exists=True, path_type=Path),
    help="also replace the benchmark table of this README",
)
def main(root, work, weights, device, threads, scenes, seed, output, readme) -> None:
    """Benchmark every scene folder (images/ + gt.json) under ROOT."""
    folders = sorted(
        p for p in root.iterdir() if (p / "gt.json").is_file() and (p / "images").is_dir()
    )
    folders = [p for p in folders if not scenes or p.name in scenes]
    if not folders:
        raise click.ClickException(f"no scene folder with images/ and gt.json under {root}")
    geometry = GeometryOptions(random_seed=seed)
    options = BenchmarkOptions(work, resolve_weights(weights), device, threads, geometry)
    start = time.perf_counter()
    rows, raw_seconds = [], 0.0
    try:
        for scene in folders:
            scene_rows, scene_raw_seconds = run_scene(scene, options)
            rows += scene_rows
            raw_seconds += scene_raw_seconds
    except (colmap.DatabaseError, WeightsError, ValueError) as error:
        raise click.ClickException(str(error)) from None
    header = (
        f"Strecha, pycolmap {pycolmap.__version__} CPU SIFT, {threads} threads, RANSAC seed "
        f"{seed}, SC-Net on "
        f"{resolve_device(options.device)}, weights: "
        f"{options.weights.name if options.weights else 'none (SC-Net skipped)'}; whole run "
        f"{time.perf_counter() - start:.0f} s, of which {raw_seconds:.0f} s building raw "
        "databases (0: cached). AUC / mAP in %, pose error = max(rotation, translation angle); "
        "P / R / F per pair against Sampson labels (4 px); bad = verified pairs with inlier "
        "precision < 0.5; centre errors in ground-truth units after a Sim(3) alignment."
    )
    text = table(rows, header)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(text + "\n")
    (work / "results.json").write_text(json.dumps([ev.to_json(asdict(r)) for r in rows], indent=1))
    if readme is not None:
        replace_readme_table(readme, text)
    click.echo(text)


if __name__ == "__main__":
    main()

"""Benchmark verification methods on Strecha-style scenes: pair metrics, SfM, wall times.

    nice -n 10 python pipelines/benchmark_strecha.py STRECHA_DIR \
        --output outputs/benchmark_strecha.md --docs docs/benchmarks.md [--seed N]

Every scene folder under STRECHA_DIR holds ``images/`` and ``gt.json`` (see
``scnet_sfm.evaluate``). Per scene, the library's stages make the raw databases, cached under
``--work``: ``scnet_sfm.extract`` (SIFT on the CPU, one shared camera) once, then
``scnet_sfm.match`` (exhaustive, no verification) on a copy per variant: ``ratio`` (COLMAP's
default matching: ratio test 0.8, cross check) and ``mnn`` (mutual nearest neighbours, no
ratio test). A fresh copy of each is then verified by every method (``scnet_sfm.baselines``):

- ``colmap``, ``colmap+chance``, ``magsac-F``, ``magsac-E``: the baselines;
- ``scnet-hybrid`` / ``scnet-threshold``: ``scnet-sfm verify`` in each inlier mode (skipped,
  with a message, when there are no weights).

Each verified copy is evaluated with ``scnet_sfm.evaluate`` and mapped with
``scnet_sfm.reconstruct`` (incremental; the largest model is scored). Verification times include
reading and writing the database; SC-Net runs on ``--device``. One table, one run: raw databases
are the only thing reused. Outputs: the markdown table (``--output``, and the section between
the ``benchmark_strecha`` markers of ``--docs``), ``<work>/results.json`` (every metric),
``<work>/plots/`` (pose-error curves per scene and variant; SC-Net's F-score against the logit
threshold per scene), and per-pair caches beside the verified copies in ``<work>/runs/``.
"""

import json
import time
import zlib  # noqa: F401  (before pycolmap; see scnet_sfm/__init__.py)
from dataclasses import asdict, dataclass, field
from pathlib import Path

import click
import pycolmap

from scnet_sfm import baselines, colmap
from scnet_sfm import evaluate as ev
from scnet_sfm.baselines import MethodResult, Verifier
from scnet_sfm.device import DEVICES, resolve_device
from scnet_sfm.errors import ScnetError
from scnet_sfm.extract import ExtractionOptions, extract_features
from scnet_sfm.match import MatchingOptions
from scnet_sfm.model.weights import default_weights_path
from scnet_sfm.reconstruct import ReconstructOptions
from scnet_sfm.two_view import GeometryOptions
from scnet_sfm.verify import MODES, VerifyOptions, VerifyRun

SECTION = "benchmark_strecha"
# Every column; one run has one seed, which the header names.
COLUMNS = tuple(name for name in baselines.COLUMNS if name != "seed")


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
    device: str
    num_threads: int
    geometry: GeometryOptions = field(default_factory=GeometryOptions)

    @property
    def seed(self) -> int:
        return self.geometry.random_seed


def raw_databases(scene: Path, options: BenchmarkOptions) -> dict[str, Path]:
    """The cached raw-match database of each variant, built when missing."""
    cache = options.work / "raw" / scene.name
    cache.mkdir(parents=True, exist_ok=True)
    features = cache / "features.db"
    extraction = ExtractionOptions(
        single_camera=True, device="cpu", num_threads=options.num_threads
    )
    extract_features(features, scene / "images", extraction, progress=False)
    variants = {
        "ratio": MatchingOptions(device="cpu", num_threads=options.num_threads),
        "mnn": MatchingOptions(mutual_nn=True, device="cpu", num_threads=options.num_threads),
    }
    return {
        variant: baselines.build_once(
            cache / f"{variant}.db", lambda p, m=matching: baselines.matched_copy(features, p, m)
        )
        for variant, matching in variants.items()
    }


def methods(options: BenchmarkOptions) -> dict[str, Verifier]:
    """Verifiers by name; the SC-Net ones only with weights."""
    table = baselines.baseline_verifiers(options.geometry, options.num_threads)
    if options.weights is not None:
        run = VerifyRun(
            device=options.device, num_threads=options.num_threads, backup=False, progress=False
        )
        for mode in MODES:
            verify = VerifyOptions(weights=options.weights, mode=mode, geometry=options.geometry)
            table[f"scnet-{mode}"] = baselines.scnet_verifier(verify, run)
    return table


def run_scene(scene: Path, options: BenchmarkOptions) -> tuple[list[MethodResult], float]:
    """Every method on every variant of one scene; returns the rows and the seconds spent
    building raw databases (about 0 when all were cached)."""
    rows, sweeps = [], {}
    gt = ev.load_ground_truth(scene / "gt.json")
    start = time.perf_counter()
    databases = raw_databases(scene, options)
    raw_seconds = time.perf_counter() - start
    plots = options.work / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    for variant, raw in databases.items():
        curves = {}
        for name, verify in methods(options).items():
            row, curves[name] = run_method(scene, gt, variant, raw, name, verify, options)
            click.echo(f"{scene.name} {variant} {name}: {_short(row)}", err=True)
            rows.append(row)
        ev.plot_pose_curves(curves, plots / f"{scene.name}-{variant}-pose.png")
        if options.weights is not None:
            sweeps[variant] = logit_sweep(raw, gt, options)
    if sweeps:
        ev.plot_threshold_sweeps(sweeps, plots / f"{scene.name}-fscore.png")
    return rows, raw_seconds


def run_method(
    scene: Path,
    gt: ev.GroundTruth,
    variant: str,
    raw: Path,
    name: str,
    verify: Verifier,
    options: BenchmarkOptions,
) -> tuple[MethodResult, list[float]]:
    """One method on one variant: its row and the pose errors of the overlapping pairs (for the
    curves)."""
    run = baselines.verify_and_evaluate(
        verify,
        raw,
        options.work / "runs" / scene.name / variant / f"{name}.db",
        gt,
        image_dir=scene / "images",
        mapping=ReconstructOptions(num_threads=options.num_threads),
    )
    if run.no_model:
        click.echo(f"{scene.name} {variant} {name}: no model ({run.no_model})", err=True)
    errors = [p.pose_error for p in run.evaluation.predictions if p.overlap]
    return run.row(scene.name, variant, name, options.seed), errors


def logit_sweep(raw: Path, gt: ev.GroundTruth, options: BenchmarkOptions) -> ev.ThresholdSweep:
    """SC-Net's per-pair F-score on the raw matches against the logit threshold."""
    with colmap.open_read_only(raw) as reader:
        truths = ev.label_pairs(reader, gt, ev.EvaluateOptions())
    logits = ev.score_raw_matches(raw, options.weights, options.device)
    return ev.sweep_logit_threshold(truths, logits)


def _short(row: MethodResult) -> str:
    auc = "/".join(f"{v:.1f}" for v in row.pairs.auc.values())
    registered = row.reconstruction.registered_images if row.reconstruction else 0
    return f"AUC {auc}, F {row.pairs.mean_pair_f_score:.3f}, {registered} registered"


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
    "--docs",
    type=click.Path(dir_okay=False, exists=True, path_type=Path),
    help=f"also replace the {SECTION} section of this page (docs/benchmarks.md)",
)
def main(root, work, weights, device, threads, scenes, seed, output, docs) -> None:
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
        header = (
            f"Strecha, pycolmap {pycolmap.__version__} CPU SIFT, {threads} threads, RANSAC "
            f"seed {seed}, SC-Net on {resolve_device(options.device)}, weights: "
            f"{options.weights.name if options.weights else 'none (SC-Net skipped)'}; whole run "
            f"{time.perf_counter() - start:.0f} s, of which {raw_seconds:.0f} s building raw "
            "databases (0: cached). AUC / mAP in %, pose error = max(rotation, translation "
            "angle); P / R / F per pair against Sampson labels (4 px), F = mean of per-pair F; "
            "bad = verified pairs with inlier precision < 0.5; centre errors in ground-truth "
            "units after a Sim(3) alignment."
        )
        text = f"{header}\n\n{baselines.table(rows, COLUMNS)}"
        if docs is not None:
            baselines.replace_section(docs, SECTION, text)
    except ScnetError as error:
        raise click.ClickException(str(error)) from None
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(text + "\n")
    (work / "results.json").write_text(json.dumps([ev.to_json(asdict(r)) for r in rows], indent=1))
    click.echo(text)


if __name__ == "__main__":
    main()

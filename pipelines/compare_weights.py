"""Choose SC-Net weights on reconstructed scenes, never on the test scenes; measure them
against COLMAP over several RANSAC seeds.

    nice -n 10 python pipelines/compare_weights.py \
        --pseudo sacre_coeur=DATA/sacre_coeur/images \
        --pseudo-one-camera freiburg=DATA/photos/freiburg/images \
        --strecha DATA/strecha \
        --weights scnet_sfm/model/weights/scnet-small.safetensors \
        --weights RUN_DIR/checkpoints/step_0004500.safetensors \
        --work outputs/compare_weights --output outputs/compare_weights.md \
        --seed 0 --seed 1 --seed 2

Scenes, each verified with both raw-match variants (``mnn``: mutual nearest neighbours, no
ratio test; ``ratio``: COLMAP's ratio test):

- held-apart scenes, the ones weights are chosen on (docs/experiments.md, "How weights are
  chosen"): ``--pseudo`` / ``--pseudo-one-camera`` photo folders, labelled by COLMAP's own
  model of them and built once under ``--work`` (``graph_benchmark.pseudo_scene``, the scenes
  of ``pipelines/bench_graph.py``), and SCENE folders that ``pipelines/finetune_real.py``
  builds (its ``OUT/scenes/<scene>``: ``sparse/0``, the model; ``raw.db``, the mnn matches;
  ``colmap.db``, COLMAP's ratio-test matches);
- test scenes, reported apart and never part of the choice: ``--strecha``, every folder with
  ``images/`` and ``gt.json`` under it (``graph_benchmark.strecha_scenes``).

Raw databases are built once under ``--work/raw``. Each method verifies a fresh copy of each
raw database per seed: the ``colmap`` baseline (``scnet_sfm.baselines``) and ``scnet-sfm
verify`` with its defaults (the view-graph stage included) and each weights file;
``scnet_sfm.evaluate`` scores the copy (for a pseudo scene, the pairs of images its model
registered). A finished copy is kept with a record of what made it (the weights' content, the
source of verify's decision and graph stage), and a rerun with the same ``--work`` only
scores it again: a stopped comparison resumes, and adding weights costs only their rows. A
checkpoint's method name is ``<run folder>-<step>``; other weights are named by their stem.
The output: every row, then per group of scenes the mean over its rows of each method (the
rule reads the held-apart one) and each method's gap to COLMAP per matching.

The ratio variant of a pseudo scene is biased towards ``colmap``: the model was built from
COLMAP's verification of exactly those matches. The mnn variant has no such bias.
"""

import functools
import hashlib
import json
import zlib  # noqa: F401  (before pycolmap; see scnet_sfm/__init__.py)
from dataclasses import dataclass
from pathlib import Path

import click

from scnet_sfm import baselines
from scnet_sfm import evaluate as ev
from scnet_sfm import graph_benchmark as gb
from scnet_sfm.baselines import MethodResult, MethodRun, Verifier
from scnet_sfm.device import DEVICES
from scnet_sfm.errors import DatabaseError, ScnetError
from scnet_sfm.train.checkpoints import weights_label
from scnet_sfm.two_view import GeometryOptions
from scnet_sfm.verify import VerifyOptions, VerifyRun

# The raw database of each variant in a finetune_real scene folder.
FINETUNE_DATABASES = {"mnn": "raw.db", "ratio": "colmap.db"}
HELD_APART, TEST = "held-apart scenes (the rule)", "test scenes (never for choosing)"
COLUMNS = (
    "scene",
    "matching",
    "method",
    "seed",
    "pairs (GT overlap)",
    "verified",
    "bad",
    "AUC@5",
    "AUC@10",
    "AUC@20",
    "F",
)


@dataclass(frozen=True)
class Scene:
    """One scene to compare on.

    Attributes:
        name: its name in the table.
        group: :data:`HELD_APART` or :data:`TEST`.
        databases: the raw database of each matching variant.
        ground_truth: a COLMAP model folder or gt.json.
    """

    name: str
    group: str
    databases: dict[str, Path]
    ground_truth: Path


def finetune_scene(folder: Path) -> Scene:
    """A held-apart scene folder built by ``pipelines/finetune_real.py``."""
    databases = {variant: folder / name for variant, name in FINETUNE_DATABASES.items()}
    model = folder / "sparse" / "0"
    for path in (model, *databases.values()):
        if not path.exists():
            raise DatabaseError(f"{path} not found: build it with pipelines/finetune_real.py")
    return Scene(folder.name, HELD_APART, databases, model)


def bench_scene(scene: gb.BenchScene, options: gb.BenchOptions) -> Scene:
    """A benchmark scene (Strecha or pseudo) with its raw databases, built when missing."""
    group = TEST if scene.kind == "strecha" else HELD_APART
    return Scene(scene.name, group, gb.raw_databases(scene, options), scene.gt_path)


@dataclass(frozen=True)
class Method:
    """One method of the comparison.

    Attributes:
        verify: verifies a database in place.
        key: what its result depends on apart from the scene, matching and seed: for
            scnet-sfm, the weights' content and the source of its decision and graph stage.
    """

    verify: Verifier
    key: str


def methods(weights: list[Path], run: VerifyRun, geometry: GeometryOptions) -> dict[str, Method]:
    """COLMAP's verification and verify's defaults with each weights file, by name."""
    colmap = baselines.baseline_verifiers(geometry, run.num_threads)["colmap"]
    table = {"colmap": Method(colmap, "colmap")}
    code = f"pairwise={gb.PAIRWISE_SOURCE} graph={gb.GRAPH_SOURCE}"
    for path in weights:
        options = VerifyOptions(weights=path, geometry=geometry)
        table[weights_label(path)] = Method(
            baselines.scnet_verifier(options, run), f"weights_sha256={_digest(path)} {code}"
        )
    return table


@functools.cache
def _digest(path: Path) -> str:
    """The weights' content hash, read once per run (every scene and seed asks for it)."""
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def verified_once(method: Method, raw: Path, copy: Path, gt: ev.GroundTruth) -> MethodRun:
    """``method`` on a fresh copy of ``raw`` at ``copy``, evaluated; a copy that a run with
    the same key finished (its ``.done.json`` record) is only evaluated again, from its
    predictions cache, so that a stopped comparison resumes and new weights cost only their
    own rows."""
    record = copy.with_name(f"{copy.name}.done.json")
    done = _read_record(record) if copy.exists() else None
    if done is not None and done["key"] == method.key:
        return MethodRun(done["verify_seconds"], ev.evaluate_database(copy, gt, raw_path=raw))
    record.unlink(missing_ok=True)
    result = baselines.verify_and_evaluate(method.verify, raw, copy, gt)
    partial = record.with_name(f"{record.name}.partial")
    partial.write_text(json.dumps({"key": method.key, "verify_seconds": result.verify_seconds}))
    partial.replace(record)  # a kill never leaves a record of an unfinished copy
    return result


def _read_record(path: Path) -> dict | None:
    """A finished copy's record; None where there is none or it is unreadable (rerun)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def compare_scene(
    scene: Scene, weights: list[Path], work: Path, run: VerifyRun, seed: int
) -> list[MethodResult]:
    """Every method on both variants of one scene, with one RANSAC seed."""
    gt = ev.load_ground_truth(scene.ground_truth)
    rows = []
    table = methods(weights, run, GeometryOptions(random_seed=seed))
    for variant, raw in scene.databases.items():
        for name, method in table.items():
            copy = work / "runs" / scene.name / variant / f"{name}-seed{seed}.db"
            result = verified_once(method, raw, copy, gt)
            rows.append(result.row(scene.name, variant, name, seed))
            click.echo(baselines.table_row(rows[-1], COLUMNS), err=True)
    return rows


def report(rows: list[MethodResult], groups: dict[str, str]) -> str:
    """Every row, then per group of scenes the method means and the gaps to COLMAP."""
    text = baselines.table(rows, COLUMNS)
    for group in dict.fromkeys(groups.values()):
        own = [row for row in rows if groups[row.scene] == group]
        summary = baselines.method_summary(own)
        text += f"\n\n{group}:\n\n{summary}\n\n{baselines.gap_summary(own)}"
    return text


@click.command()
@click.argument("folders", nargs=-1, type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option(
    "--pseudo",
    multiple=True,
    metavar="NAME=FOLDER",
    help="held-apart photos labelled by COLMAP's own model of them, one camera per photo",
)
@click.option(
    "--pseudo-one-camera",
    multiple=True,
    metavar="NAME=FOLDER",
    help="likewise, frames of one camera",
)
@click.option(
    "--strecha",
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    help="test scenes (images/ + gt.json each), reported apart from the held-apart ones",
)
@click.option(
    "--max-image-size",
    default=1024,
    show_default=True,
    help="longer side of the --pseudo photos (Strecha: full size)",
)
@click.option(
    "--weights",
    "weights",
    multiple=True,
    required=True,
    type=click.Path(dir_okay=False, exists=True, path_type=Path),
    help="SC-Net weights to compare (repeatable).",
)
@click.option("--work", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option("--output", type=click.Path(dir_okay=False, path_type=Path), default=None)
@click.option("--threads", default=2, show_default=True)
@click.option(
    "--seed",
    "seeds",
    multiple=True,
    type=int,
    default=(0,),
    show_default=True,
    help="RANSAC seed (repeatable: single pairs swing these small scenes, so average seeds)",
)
@click.option("--device", type=click.Choice(DEVICES), default="auto")
def main(
    folders, pseudo, pseudo_one_camera, strecha, max_image_size, weights, work, output, threads,
    seeds, device,
) -> None:  # fmt: skip
    """Compare COLMAP's verification and SC-Net WEIGHTS on held-apart and test scenes
    (FOLDERS: scene folders of pipelines/finetune_real.py)."""
    labels = [weights_label(path) for path in weights]
    if len(set(labels)) != len(labels) or "colmap" in labels:
        raise click.ClickException(f"weights need distinct file names, got {labels}")
    run = VerifyRun(device=device, num_threads=threads, backup=False, progress=False)
    try:
        options = gb.BenchOptions(work, num_threads=threads)
        sources = gb.pseudo_scenes(pseudo, False, options, max_image_size)
        sources += gb.pseudo_scenes(pseudo_one_camera, True, options, max_image_size)
        sources += gb.strecha_scenes(strecha, threads) if strecha else []
        scenes = [finetune_scene(folder) for folder in folders]
        scenes += [bench_scene(scene, options) for scene in sources]
        if not scenes:
            raise click.UsageError("no scene: give FOLDERS, --pseudo or --strecha")
        rows = [
            row
            for seed in seeds
            for scene in scenes
            for row in compare_scene(scene, list(weights), work, run, seed)
        ]
    except ScnetError as error:
        raise click.ClickException(str(error)) from None
    text = report(rows, {scene.name: scene.group for scene in scenes})
    click.echo(text)
    if output is not None:
        output.write_text(text + "\n")


if __name__ == "__main__":
    main()

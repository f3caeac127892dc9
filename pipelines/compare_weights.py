"""Choose SC-Net weights on reconstructed scenes, never on the test scenes.

    nice -n 10 python pipelines/compare_weights.py SCENES_DIR/sacre_coeur SCENES_DIR/freiburg \
        --weights scnet_sfm/model/weights/scnet-small.safetensors \
        --weights RUN_DIR/checkpoints/step_0004500.safetensors \
        --work outputs/compare_weights --output outputs/compare_weights.md \
        --seed 0 --seed 1 --seed 2

Every scene folder is one that ``pipelines/finetune_real.py`` builds (SCENES_DIR is its
``OUT/scenes``): ``sparse/0`` (COLMAP's
model, the pseudo ground truth, as YFCC's and SUN3D's were made), ``raw.db`` (mutual nearest-
neighbour matches) and ``colmap.db`` (COLMAP's ratio-test matches, with its geometries). Each
method verifies a fresh copy of each database under ``--work``: the ``colmap`` baseline
(``scnet_sfm.baselines``) and the hybrid mode of ``scnet-sfm verify`` with each weights file;
``scnet_sfm.evaluate`` scores the copy against the model (pairs of registered images only).
A checkpoint's method name is ``<run folder>-<step>``; other weights are named by their stem.

The ratio variant is biased towards ``colmap``: the model was built from COLMAP's verification of
exactly those matches. The mutual-nearest-neighbour variant has no such bias.
"""

import zlib  # noqa: F401  (before pycolmap; see scnet_sfm/__init__.py)
from pathlib import Path

import click

from scnet_sfm import baselines
from scnet_sfm import evaluate as ev
from scnet_sfm.baselines import MethodResult, Verifier
from scnet_sfm.device import DEVICES
from scnet_sfm.errors import DatabaseError, ScnetError
from scnet_sfm.two_view import GeometryOptions
from scnet_sfm.verify import VerifyOptions, VerifyRun

VARIANTS = {"mnn": "raw.db", "ratio": "colmap.db"}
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


def methods(weights: list[Path], run: VerifyRun, geometry: GeometryOptions) -> dict[str, Verifier]:
    """COLMAP's verification and the hybrid mode with each weights file, by name."""
    table = {"colmap": baselines.baseline_verifiers(geometry, run.num_threads)["colmap"]}
    for path in weights:
        options = VerifyOptions(weights=path, geometry=geometry)
        table[_label(path)] = baselines.scnet_verifier(options, run)
    return table


def compare_scene(
    scene: Path, weights: list[Path], work: Path, run: VerifyRun, seed: int
) -> list[MethodResult]:
    """Every method on both variants of one scene, with one RANSAC seed."""
    gt = ev.load_ground_truth(scene / "sparse" / "0")
    rows = []
    for variant, filename in VARIANTS.items():
        raw = scene / filename
        if not raw.is_file():
            raise DatabaseError(f"{raw} not found: build the scene with pipelines/finetune_real.py")
        for method, verify in methods(weights, run, GeometryOptions(random_seed=seed)).items():
            copy = work / scene.name / variant / f"{method}-seed{seed}.db"
            result = baselines.verify_and_evaluate(verify, raw, copy, gt)
            rows.append(result.row(scene.name, variant, method, seed))
            click.echo(baselines.table_row(rows[-1], COLUMNS), err=True)
    return rows


def _label(path: Path) -> str:
    """A method name from a weights path: its file stem, with the run folder for checkpoints."""
    if path.parent.name == "checkpoints":
        return f"{path.parents[1].name}-{path.stem}"
    return path.stem


@click.command()
@click.argument(
    "scenes", nargs=-1, required=True, type=click.Path(file_okay=False, exists=True, path_type=Path)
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
def main(scenes, weights, work, output, threads, seeds, device) -> None:
    """Compare COLMAP's verification and SC-Net WEIGHTS on reconstructed SCENES."""
    labels = [_label(path) for path in weights]
    if len(set(labels)) != len(labels) or "colmap" in labels:
        raise click.ClickException(f"weights need distinct file names, got {labels}")
    run = VerifyRun(device=device, num_threads=threads, backup=False, progress=False)
    try:
        rows = [
            row
            for seed in seeds
            for scene in scenes
            for row in compare_scene(scene, list(weights), work, run, seed)
        ]
    except ScnetError as error:
        raise click.ClickException(str(error)) from None
    text = baselines.table(rows, COLUMNS) + "\n\n" + baselines.method_summary(rows)
    click.echo(text)
    if output is not None:
        output.write_text(text + "\n")


if __name__ == "__main__":
    main()

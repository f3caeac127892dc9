"""Choose SC-Net weights on reconstructed scenes, never on the test scenes.

    nice -n 10 python pipelines/compare_weights.py outputs/finetune_real/scenes/sacre_coeur \
        outputs/finetune_real/scenes/freiburg \
        --weights scnet_sfm/model/weights/scnet-small.safetensors \
        --weights outputs/train_small/2-small_hard_synthetic/checkpoints/step_0004500.safetensors \
        --work outputs/compare_weights --output outputs/compare_weights.md \
        --seed 0 --seed 1 --seed 2

Every scene folder is one that ``pipelines/finetune_real.py`` builds: ``sparse/0`` (COLMAP's
model, the pseudo ground truth, as YFCC's and SUN3D's were made), ``raw.db`` (mutual nearest-
neighbour matches) and ``colmap.db`` (COLMAP's ratio-test matches, with its geometries). Each
method verifies a fresh copy of each database under ``--work``: ``colmap`` (pycolmap's
``geometric_verification``) and the hybrid mode of ``scnet-sfm verify`` with each weights file;
``scnet_sfm.evaluate`` scores the copy against the model (pairs of registered images only).

The ratio variant is biased towards ``colmap``: the model was built from COLMAP's verification of
exactly those matches. The mutual-nearest-neighbour variant has no such bias.
"""

import zlib  # noqa: F401  (before pycolmap; see scnet_sfm/__init__.py)
from dataclasses import dataclass
from pathlib import Path

import click

from scnet_sfm import baselines, colmap
from scnet_sfm import evaluate as ev
from scnet_sfm.device import DEVICES
from scnet_sfm.errors import DatabaseError, WeightsError
from scnet_sfm.two_view import GeometryOptions
from scnet_sfm.verify import VerifyOptions, verify_database

VARIANTS = {"mnn": "raw.db", "ratio": "colmap.db"}


@dataclass(frozen=True)
class Row:
    """One (scene, variant, method) result."""

    scene: str
    variant: str
    method: str
    seed: int
    scores: ev.PairScores

    def markdown(self) -> str:
        s = self.scores
        auc = " | ".join(f"{value:.1f}" for value in s.auc.values())
        return (
            f"| {self.scene} | {self.variant} | {self.method} | {self.seed} | "
            f"{s.pairs} ({s.overlap_pairs}) | {s.verified_pairs} | {s.bad_pairs} | {auc} | "
            f"{s.f_score:.3f} |"
        )


def compare_scene(
    scene: Path, weights: list[Path], work: Path, threads: int, device: str, seed: int
) -> list[Row]:
    """Every method on both variants of one scene, with one RANSAC seed."""
    gt = ev.load_ground_truth(scene / "sparse" / "0")
    methods = {"colmap": None, **{_label(path): path for path in weights}}
    rows = []
    for variant, filename in VARIANTS.items():
        raw = scene / filename
        if not raw.is_file():
            raise DatabaseError(f"{raw} not found: build the scene with pipelines/finetune_real.py")
        for method, path in methods.items():
            copy = work / scene.name / variant / f"{method}-seed{seed}.db"
            copy.parent.mkdir(parents=True, exist_ok=True)
            colmap.fresh_copy(raw, copy)
            geometry = GeometryOptions(random_seed=seed)
            if path is None:
                baselines.colmap_verification(copy, geometry.to_pycolmap(), threads)
            else:
                options = VerifyOptions(
                    weights=path,
                    device=device,
                    geometry=geometry,
                    backup=False,
                    progress=False,
                    num_threads=threads,
                )
                verify_database(copy, options)
            scores = ev.evaluate_database(copy, gt, raw_path=raw).pairs
            rows.append(Row(scene.name, variant, method, seed, scores))
            click.echo(rows[-1].markdown(), err=True)
    return rows


def _label(path: Path) -> str:
    """A method name from a weights path: its file stem, with the run folder for checkpoints."""
    if path.parent.name == "checkpoints":
        return f"{path.parents[1].name}-{path.stem}"
    return path.stem


def table(rows: list[Row]) -> str:
    header = (
        "| scene | matching | method | seed | pairs (GT overlap) | verified | bad | AUC@5 | "
        "AUC@10 | AUC@20 | F |\n|---|---|---|---|---|---|---|---|---|---|---|"
    )
    return "\n".join([header, *(row.markdown() for row in rows)])


def summary(rows: list[Row]) -> str:
    """Per method, AUC@5 and F averaged over every scene, variant and seed (the choice rule's
    figure), and the bad pairs summed."""
    lines = ["| method | mean AUC@5 | mean F | bad pairs |", "|---|---|---|---|"]
    for method in dict.fromkeys(row.method for row in rows):
        own = [row.scores for row in rows if row.method == method]
        auc = sum(next(iter(s.auc.values())) for s in own) / len(own)
        f_score = sum(s.f_score for s in own) / len(own)
        lines.append(f"| {method} | {auc:.2f} | {f_score:.3f} | {sum(s.bad_pairs for s in own)} |")
    return "\n".join(lines)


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
    try:
        rows = [
            row
            for seed in seeds
            for scene in scenes
            for row in compare_scene(scene, list(weights), work, threads, device, seed)
        ]
    except (DatabaseError, WeightsError, ev.EvaluationError) as error:
        raise click.ClickException(str(error)) from None
    text = table(rows) + "\n\n" + summary(rows)
    click.echo(text)
    if output is not None:
        output.write_text(text + "\n")


if __name__ == "__main__":
    main()

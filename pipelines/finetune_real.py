"""Fine-tune SC-Net weights on real SIFT matches labelled by COLMAP's own reconstructions.

    nice -n 10 python pipelines/finetune_real.py configs/train/finetune_real.yaml \
        --out outputs/finetune_real --sacre-coeur DATA/sacre_coeur/images \
        --phototourism DATA/photos/phototourism/images --freiburg DATA/photos/freiburg/images

Per scene (Sacre Coeur; each Photo Tourism landmark with at least ``--min-images`` photos;
the Freiburg frames), under ``OUT/scenes/<scene>/``:

1. ``features.db``: pycolmap SIFT, extracted once (one shared camera for the Freiburg frames,
   one camera per photo for internet photos).
2. ``colmap.db`` + ``sparse/<n>``: the pseudo ground truth, COLMAP's own chain on a copy of
   the features: exhaustive matching with the ratio test (COLMAP's defaults), pycolmap
   geometric verification (scnet-sfm's GeometryOptions, COLMAP's 4 px / 15 inliers) and
   incremental mapping. SC-Net plays no part in it; the largest model is the reference.
3. ``raw.db``: another copy of the same features (same cameras, images and keypoints) with
   raw mutual nearest-neighbour matches (no ratio test, cross check, no verification): what
   SC-Net verifies in the Strecha benchmark's ``mnn`` variant.
4. ``pairs.h5``: ``export_colmap_pairs(raw.db, model)``: every raw match labelled by the
   model's poses and refined cameras.

Training (``OUT/train``, ``scnet_sfm.train``) starts from ``init_weights`` of the config (the
shipped weights) and draws from ``OUT/train.h5``: the real pairs of every scene but the
validation scene, each repeated ``--real-repeat`` times, mixed with
``data.synthetic.train_pairs`` generated pairs (a seed stream the shipped weights never saw),
so that the few real pairs steer the weights without the run forgetting the generic case.
Validation runs on the held-apart real scene (``OUT/val.h5``, at most ``--val-max-pairs``
pairs). ``OUT/report.json`` holds the per-scene pseudo-ground-truth statistics, the
validation of the initial weights and the final one; ``OUT/training_curve.png`` the curves.
Every stage resumes: built databases, models and pairs files are kept (``--resume``
continues an interrupted training run).
"""

from __future__ import annotations

import dataclasses
import json
import zlib  # noqa: F401  (before pycolmap; see scnet_sfm/__init__.py)
from collections.abc import Iterator
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

import click

from scnet_sfm import baselines
from scnet_sfm.data.dataset import PairDataset, PairRecord, synthetic_records, write_pairs
from scnet_sfm.data.from_colmap import ExportOptions, export_colmap_pairs
from scnet_sfm.errors import ConfigError, DatabaseError, MappingError, ScnetError
from scnet_sfm.extract import ExtractionOptions, extract_features, list_images
from scnet_sfm.match import MatchingOptions
from scnet_sfm.reconstruct import ReconstructOptions, reconstruct
from scnet_sfm.train import (
    TrainConfig,
    fit,
    format_scores,
    plot_training_curves,
    validate_weights,
)
from scnet_sfm.two_view import GeometryOptions

# scnet_sfm.train draws its own synthetic splits from seed and seed + 1.
SYNTHETIC_SEED_OFFSET = 2


@dataclass(frozen=True)
class Scene:
    """One collection of photos of one place; ``images`` may be a folder of links."""

    name: str
    images: Path
    single_camera: bool


@dataclass(frozen=True)
class SceneReport:
    """Pseudo ground truth of one scene and the pairs exported from its raw matches."""

    scene: str
    images: int
    registered: int
    model: str
    pairs_total: int
    pairs_written: int
    matches: int
    inliers: int
    skipped: dict

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / self.matches if self.matches else 0.0

    def summary(self) -> str:
        return (
            f"{self.scene}: {self.registered}/{self.images} images registered, "
            f"{self.pairs_written} of {self.pairs_total} raw pairs exported, label inlier ratio "
            f"{self.inlier_ratio:.1%} ({self.inliers} of {self.matches} matches)"
        )


# --------------------------------------------------------------------------- scenes


def landmark_scenes(folder: Path, links: Path, min_images: int) -> list[Scene]:
    """One scene per landmark of a Photo Tourism folder (names <landmark>_<id>_<id>.jpg),
    as a folder of links under ``links``; landmarks with fewer than min_images are left out."""
    by_landmark: dict[str, list[str]] = {}
    for name in list_images(folder):
        by_landmark.setdefault(name.rsplit("_", 2)[0], []).append(name)
    scenes = []
    for landmark, names in sorted(by_landmark.items()):
        if len(names) < min_images:
            click.echo(f"skipping {landmark}: {len(names)} photos (< {min_images})", err=True)
            continue
        target = links / landmark
        target.mkdir(parents=True, exist_ok=True)
        for name in names:
            link = target / name
            if not link.is_symlink():
                link.symlink_to((folder / name).resolve())
        scenes.append(Scene(landmark, target, single_camera=False))
    return scenes


def colmap_verified_copy(features: Path, path: Path, threads: int) -> None:
    """COLMAP's default chain: ratio-test matching, then its geometric verification."""
    baselines.matched_copy(features, path, MatchingOptions(device="cpu", num_threads=threads))
    baselines.colmap_verification(path, GeometryOptions(), threads)


def pseudo_ground_truth(scene: Scene, root: Path, threads: int, max_pairs: int | None):
    """Build the scene's databases, reference model and labelled pairs (module docstring)."""
    root.mkdir(parents=True, exist_ok=True)
    features = root / "features.db"
    extraction = ExtractionOptions(
        single_camera=scene.single_camera, device="cpu", num_threads=threads
    )
    extract_features(features, scene.images, extraction, progress=False)
    colmap_db = baselines.build_once(
        root / "colmap.db", lambda p: colmap_verified_copy(features, p, threads)
    )
    mapped = reconstruct(
        colmap_db,
        scene.images,
        root / "sparse",
        ReconstructOptions(num_threads=threads),
        progress=False,
    )
    model = max(mapped.models, key=lambda m: m.registered_images)
    raw_matching = MatchingOptions(mutual_nn=True, device="cpu", num_threads=threads)
    raw = baselines.build_once(
        root / "raw.db", lambda p: baselines.matched_copy(features, p, raw_matching)
    )
    pairs = root / "pairs.h5"
    export = export_colmap_pairs(
        raw,
        model.path,
        pairs,
        ExportOptions(max_pairs=max_pairs, source=scene.name, overwrite=True),
    )
    report = SceneReport(
        scene=scene.name,
        images=mapped.images,
        registered=model.registered_images,
        model=model.path,
        pairs_total=export.pairs_total,
        pairs_written=export.pairs_written,
        matches=export.matches,
        inliers=export.inliers,
        skipped=export.skipped,
    )
    return report, pairs


# --------------------------------------------------------------------------- training data


def file_records(path: Path) -> Iterator[PairRecord]:
    dataset = PairDataset(path)
    for index in range(len(dataset)):
        sample, attrs = dataset[index], dataset.attrs(index)
        yield PairRecord(
            sample.corr.numpy(),
            sample.distances.numpy(),
            sample.E.double().numpy(),
            sample.R.double().numpy(),
            sample.t.double().numpy(),
            source=attrs["source"],
            image1=attrs["image1"],
            image2=attrs["image2"],
            attrs={"pair_id": attrs["pair_id"]},
        )
    dataset.close()


def write_mix(path: Path, real: list[Path], repeat: int, config: TrainConfig) -> int:
    """The training file: each real file ``repeat`` times, then the generated pairs."""
    synthetic = config.data.synthetic
    seed = config.seed + SYNTHETIC_SEED_OFFSET
    records = chain(
        *(file_records(file) for file in real for _ in range(repeat)),
        synthetic_records(synthetic.train_pairs, synthetic.pairs, seed),
    )
    generator = {
        "real": [str(file) for file in real],
        "real_repeat": repeat,
        "synthetic_pairs": synthetic.train_pairs,
        "synthetic_seed": seed,
        "synthetic_options": dataclasses.asdict(synthetic.pairs),
    }
    return write_pairs(path, records, attrs={"generator": json.dumps(generator)}, overwrite=True)


# --------------------------------------------------------------------------- command line


@click.command()
@click.argument("config_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("outputs/finetune_real"),
    show_default=True,
)
@click.option(
    "--sacre-coeur",
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    required=True,
)
@click.option(
    "--phototourism",
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    required=True,
    help="photos of several landmarks, named <landmark>_<id>_<id>.jpg",
)
@click.option(
    "--freiburg",
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    required=True,
    help="frames of one camera",
)
@click.option("--min-images", default=3, show_default=True, help="smallest landmark kept")
@click.option("--val-scene", default="freiburg", show_default=True, help="held-apart scene")
@click.option("--val-max-pairs", default=64, show_default=True, help="validation pairs kept")
@click.option("--real-repeat", default=8, show_default=True, help="copies of each real pair")
@click.option("--threads", default=2, show_default=True, help="pycolmap threads")
@click.option("--resume", is_flag=True, help="continue the training run in OUT/train")
@click.option("--set", "overrides", multiple=True, help="override a config key: a.b=value")
def main(
    config_path,
    out,
    sacre_coeur,
    phototourism,
    freiburg,
    min_images,
    val_scene,
    val_max_pairs,
    real_repeat,
    threads,
    resume,
    overrides,
) -> None:
    """Pseudo ground truth per scene, the training files, fine-tuning and its curves."""
    try:
        config = TrainConfig.for_fine_tuning(config_path, list(overrides))
        scenes = [
            Scene("sacre_coeur", sacre_coeur, single_camera=False),
            *landmark_scenes(phototourism, out / "links", min_images),
            Scene("freiburg", freiburg, single_camera=True),
        ]
        if val_scene not in {scene.name for scene in scenes}:
            raise ConfigError(f"--val-scene {val_scene} is none of the scenes")
        reports, files = [], {}
        for scene in scenes:
            max_pairs = val_max_pairs if scene.name == val_scene else None
            try:
                report, files[scene.name] = pseudo_ground_truth(
                    scene, out / "scenes" / scene.name, threads, max_pairs
                )
            except (MappingError, DatabaseError) as error:
                if scene.name == val_scene:
                    raise
                click.echo(f"skipping {scene.name}: no pseudo ground truth ({error})", err=True)
                continue
            reports.append(report)
            click.echo(report.summary())
        real = [file for name, file in files.items() if name != val_scene]
        mix = out / "train.h5"
        if not (resume and mix.is_file()):
            click.echo(f"training pairs: {write_mix(mix, real, real_repeat, config)} in {mix}")
        data = dataclasses.replace(config.data, train=str(mix), val=str(files[val_scene]))
        config = dataclasses.replace(config, data=data)
        initial = validate_weights(config, config.init_weights)
        result = fit(config, out / "train", resume=resume)
        weights = result.weights_path
    except ScnetError as error:
        raise click.ClickException(str(error)) from None
    metrics = out / "train" / "metrics.jsonl"
    final = result.metrics  # the last validation
    figure = plot_training_curves(
        metrics, initial, out / "training_curve.png", "held-apart real scene"
    )
    summary = {
        "scenes": [{**dataclasses.asdict(r), "inlier_ratio": r.inlier_ratio} for r in reports],
        "val_scene": val_scene,
        "initial_validation": initial,
        "final_validation": final,
        "weights": str(weights),
    }
    (out / "report.json").write_text(json.dumps(summary, indent=1))
    click.echo(f"initial weights on {val_scene}: {format_scores(initial)}")
    click.echo(f"fine-tuned on {val_scene}: {format_scores(final)}")
    click.echo(f"weights: {weights}; curves: {figure}")


if __name__ == "__main__":
    main()

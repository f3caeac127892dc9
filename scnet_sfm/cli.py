"""Command line: a thin click layer over the public functions of scnet_sfm.

Importing this module loads neither torch nor pycolmap: each command imports what it runs, so
``scnet-sfm --help`` is quick. Every command that has options takes ``--config NAME|PATH`` (a
shipped preset by name, or a YAML file) and ``--set key=value`` (repeatable, dotted keys);
flags override both. Defaults live only in the option dataclasses.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import click

from . import __version__
from .device import DEVICES
from .errors import ScnetError

_DEVICE_CHOICE = click.Choice(DEVICES)


def user_errors(command):
    """Turn the errors a user can act on into one line on stderr and exit code 1."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except ScnetError as error:
            raise click.ClickException(str(error)) from None

    return wrapper


def preset_options(kind: str):
    """``--config`` and ``--set`` for a command whose options come from ``configs/<kind>/``."""

    def decorate(command):
        command = click.option(
            "--set",
            "overrides",
            multiple=True,
            metavar="KEY=VALUE",
            help="override one option (dotted key, YAML value); repeatable",
        )(command)
        return click.option(
            "--config",
            "config",
            metavar="NAME|PATH",
            help=f"a preset of configs/{kind}/ by name, or a YAML file; flags override it",
        )(command)

    return decorate


def given(**values):
    """The keyword arguments whose flag was given (unset flags are None: dataclass defaults)."""
    return {key: value for key, value in values.items() if value is not None}


@click.group()
@click.version_option(__version__, prog_name="scnet-sfm")
def main() -> None:
    """SC-Net verification of COLMAP matches, mapping, training and evaluation."""


@main.command("model-info")
@click.option("--preset", default="small", show_default=True, help="paper or small")
@click.option("--weights", type=click.Path(dir_okay=False), help="a .safetensors file instead")
@user_errors
def model_info(preset: str, weights: str | None) -> None:
    """Print a model's configuration and parameter count."""
    from .model import SCNet, SCNetConfig
    from .model.weights import load_weights

    model = load_weights(weights) if weights else SCNet(SCNetConfig.preset(preset))
    for key, value in model.config.to_dict().items():
        click.echo(f"{key}: {value}")
    click.echo(f"parameters: {sum(p.numel() for p in model.parameters()):,}")


@main.command()
@click.argument("database", type=click.Path(path_type=Path))
@preset_options("verify")
@click.option(
    "--weights", type=click.Path(path_type=Path), help="SC-Net weights (default: shipped)"
)
@click.option(
    "--mode",
    type=click.Choice(["hybrid", "threshold"]),
    help="hybrid: SC-Net prunes, pycolmap's RANSAC decides; threshold: logit > cut",
)
@click.option("--logit-threshold", type=float, help="inlier cut (threshold mode)")
@click.option("--prune-threshold", type=float, help="keep cut (hybrid mode)")
@click.option("--min-inliers", type=int, help="fewer inliers: no geometry")
@click.option("--max-error", type=float, help="RANSAC error threshold in pixels")
@click.option(
    "--max-chance", type=float, help="reject a geometry random matches reach this likely (1: off)"
)
@click.option("--device", type=_DEVICE_CHOICE, help="SC-Net's device (auto: CUDA if available)")
@click.option("--batch-size", type=int, help="pairs per forward pass and transaction")
@click.option("--num-threads", type=int, help="estimation threads (0: all cores)")
@click.option("--overwrite", is_flag=True, help="re-verify pairs this tool already verified")
@click.option("--dry-run", is_flag=True, help="report what would be written, write nothing")
@click.option("--no-backup", is_flag=True, help="do not copy the database before changing it")
@click.option("--output", type=click.Path(path_type=Path), help="write into a new copy instead")
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
@click.option("--quiet", is_flag=True, help="no progress bar")
@click.option(
    "--images",
    type=click.Path(path_type=Path),
    help="image folder, for the pictures in the rerun recording",
)
@click.option("--rerun", type=click.Path(path_type=Path), help="write a rerun recording (.rrd)")
@click.option("--spawn", is_flag=True, help="open a rerun viewer (where there is a display)")
@click.option(
    "--rerun-pairs", default=100, show_default=True, help="most pairs logged (a fixed sample)"
)
@user_errors
def verify(database: Path, config, overrides, images, rerun, spawn, rerun_pairs, **flags) -> None:
    """Verify the raw matches of a COLMAP DATABASE with SC-Net; write two-view geometries."""
    from .config import load_options
    from .verify import VerifyOptions, VerifyRun, verify_database
    from .viz import pair_logger, recording

    as_json = flags.pop("as_json")
    run = VerifyRun(
        **given(device=flags.pop("device"), batch_size=flags.pop("batch_size")),
        **given(num_threads=flags.pop("num_threads"), output=flags.pop("output")),
        overwrite=flags.pop("overwrite"),
        dry_run=flags.pop("dry_run"),
        backup=not flags.pop("no_backup"),
        progress=not flags.pop("quiet") and not as_json,
    )
    keys = {name: _VERIFY_FLAG_KEYS[name] for name in flags}
    options = load_options(
        VerifyOptions, "verify", config, overrides, {keys[n]: v for n, v in flags.items()}
    )
    with (
        recording(rerun, spawn=spawn, name="scnet-sfm verify") as opened,
        pair_logger(opened, database, images, max_pairs=rerun_pairs) as on_pair,
    ):
        report = verify_database(database, options, run, on_pair=on_pair)
    click.echo(json.dumps(report.to_dict(), indent=2) if as_json else report.summary())


# Flag -> VerifyOptions key; the same keys serve `run` under its verify section.
_VERIFY_FLAG_KEYS = {
    "weights": "weights",
    "mode": "mode",
    "logit_threshold": "logit_threshold",
    "prune_threshold": "prune_threshold",
    "min_inliers": "geometry.min_num_inliers",
    "max_error": "geometry.max_error_px",
    "max_chance": "max_chance_probability",
}


@main.command()
@click.argument("verified", type=click.Path(path_type=Path))
@click.option(
    "--raw",
    type=click.Path(path_type=Path),
    help="database with the raw matches (default: VERIFIED, which keeps them)",
)
@click.option(
    "--gt",
    "gt_path",
    required=True,
    type=click.Path(path_type=Path),
    help="ground truth: a COLMAP sparse model folder or a gt.json",
)
@click.option("--model", type=click.Path(path_type=Path), help="also score this sparse model")
@click.option("--plots", type=click.Path(path_type=Path), help="write plots into this folder")
@click.option(
    "--weights",
    type=click.Path(path_type=Path),
    help="also sweep SC-Net's logit threshold on the raw matches (F-score curve)",
)
@click.option("--device", type=_DEVICE_CHOICE, default="auto", show_default=True)
@preset_options("evaluate")
@click.option("--label-threshold", type=float, help="GT-inlier Sampson distance, px")
@click.option("--min-overlap", type=int, help="shared points / GT inliers to overlap")
@click.option(
    "--predictions", type=click.Path(path_type=Path), help="per-pair cache (default: beside DB)"
)
@click.option("--json", "as_json", is_flag=True, help="print the results as JSON")
@user_errors
def evaluate(
    verified: Path,
    raw,
    gt_path,
    model,
    plots,
    weights,
    device,
    config,
    overrides,
    label_threshold,
    min_overlap,
    predictions,
    as_json,
) -> None:
    """Score the two-view geometries of a VERIFIED database (and a model) against ground truth."""
    from .config import load_options
    from .evaluate import EvaluateOptions
    from .evaluate import evaluate as run_evaluation

    flags = {"label_threshold_px": label_threshold, "min_overlap": min_overlap}
    options = load_options(EvaluateOptions, "evaluate", config, overrides, flags)
    evaluation = run_evaluation(
        verified,
        gt_path,
        raw_path=raw,
        model_path=model,
        plots_dir=plots,
        weights=weights,
        device=device,
        options=options,
        predictions_path=predictions,
    )
    click.echo(json.dumps(evaluation.to_dict(), indent=2) if as_json else evaluation.summary())


_MAPPER_CHOICE = click.Choice(["incremental", "global"])


@main.command()
@click.argument("database", type=click.Path(path_type=Path))
@click.argument("images", type=click.Path(path_type=Path))
@click.argument("output", type=click.Path(path_type=Path))
@preset_options("reconstruct")
@click.option(
    "--mapper", type=_MAPPER_CHOICE, help="pycolmap's incremental or global (GLOMAP) mapper"
)
@click.option(
    "--multiple-models/--single-model", default=None, help="map left-over images into more models"
)
@click.option(
    "--refine-intrinsics/--fix-intrinsics",
    default=None,
    help="refine focal length and distortion (fix them for known intrinsics)",
)
@click.option("--num-threads", type=int, help="CPU threads (-1: all)")
@click.option("--seed", type=int, help="random seed (-1: from the clock)")
@click.option("--overwrite", is_flag=True, help="map again, replacing OUTPUT's numbered models")
@click.option("--rerun", type=click.Path(path_type=Path), help="write a rerun recording (.rrd)")
@click.option("--spawn", is_flag=True, help="open a rerun viewer (where there is a display)")
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
@click.option("--quiet", is_flag=True, help="no progress")
@user_errors
def reconstruct(
    database: Path,
    images: Path,
    output: Path,
    config,
    overrides,
    overwrite,
    rerun,
    spawn,
    as_json,
    quiet,
    **flags,
) -> None:
    """Map a verified COLMAP DATABASE of IMAGES into sparse models OUTPUT/0, OUTPUT/1, ..."""
    from .config import load_options
    from .reconstruct import ReconstructOptions
    from .reconstruct import reconstruct as run_reconstruct
    from .viz import recording

    keys = {name: _RUN_FLAG_KEYS[name].removeprefix("reconstruct.") for name in flags}
    values = {keys[name]: value for name, value in flags.items()}
    options = load_options(ReconstructOptions, "reconstruct", config, overrides, values)
    progress = not quiet and not as_json
    with recording(rerun, spawn=spawn, name="scnet-sfm reconstruct") as opened:
        report = run_reconstruct(
            database, images, output, options, opened, overwrite=overwrite, progress=progress
        )
    click.echo(json.dumps(report.to_dict(), indent=2) if as_json else report.summary())


@main.command("run")
@click.argument("images", type=click.Path(path_type=Path))
@click.argument("workspace", type=click.Path(path_type=Path))
@preset_options("run")
@click.option("--camera-model", help="COLMAP camera model  [default: SIMPLE_RADIAL]")
@click.option("--single-camera/--no-single-camera", default=None, help="one camera for all images")
@click.option("--camera-params", help='known intrinsics, e.g. "1500,960,540,0" (f,cx,cy,k)')
@click.option("--max-image-size", type=int, help="longest image side  [default: 3200]")
@click.option("--max-num-features", type=int, help="SIFT features per image  [default: 8192]")
@click.option(
    "--matcher",
    type=click.Choice(["exhaustive", "sequential"]),
    help="pairs to match  [default: exhaustive]",
)
@click.option(
    "--mutual-nn/--ratio-test",
    default=None,
    help="mutual nearest neighbours without the ratio test (SC-Net prunes)  [default: ratio]",
)
@click.option("--max-ratio", type=float, help="ratio test threshold  [default: 0.8]")
@click.option("--max-num-matches", type=int, help="matches per pair  [default: 32768]")
@click.option("--overlap", type=int, help="sequential: following images matched  [default: 10]")
@click.option(
    "--quadratic-overlap/--no-quadratic-overlap",
    default=None,
    help="sequential: also images 2, 4, 8, ... ahead  [default: on]",
)
@click.option(
    "--weights", type=click.Path(path_type=Path), help="SC-Net weights  [default: shipped]"
)
@click.option("--batch-size", type=int, help="pairs per forward pass  [default: 16]")
@click.option(
    "--mode", type=click.Choice(["hybrid", "threshold"]), help="inlier rule  [default: hybrid]"
)
@click.option("--logit-threshold", type=float, help="inlier cut, threshold mode  [default: 0]")
@click.option("--prune-threshold", type=float, help="keep cut, hybrid mode  [default: -2]")
@click.option("--min-inliers", type=int, help="fewer inliers: no geometry  [default: 15]")
@click.option("--max-error", type=float, help="RANSAC threshold in pixels  [default: 4]")
@click.option("--max-chance", type=float, help="chance-consensus cut (1: off)  [default: 1e-10]")
@click.option("--mapper", type=_MAPPER_CHOICE, help="mapper  [default: incremental]")
@click.option(
    "--multiple-models/--single-model", default=None, help="further models  [default: on]"
)
@click.option(
    "--refine-intrinsics/--fix-intrinsics",
    default=None,
    help="refine focal length and distortion  [default: refine]",
)
@click.option("--seed", type=int, help="mapper random seed (-1: clock)  [default: 0]")
@click.option(
    "--device",
    type=_DEVICE_CHOICE,
    help="extraction, matching and SC-Net; auto: CUDA where each library has it  [default: auto]",
)
@click.option(
    "--num-threads", type=int, help="CPU threads of extraction, matching, mapping  [default: -1]"
)
@click.option("--overwrite", is_flag=True, help="verify every pair again and map again")
@click.option("--rerun", type=click.Path(path_type=Path), help="write a rerun recording (.rrd)")
@click.option("--spawn", is_flag=True, help="open a rerun viewer (where there is a display)")
@click.option(
    "--rerun-pairs", default=100, show_default=True, help="most pairs logged (a fixed sample)"
)
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
@click.option("--quiet", is_flag=True, help="no progress")
@user_errors
def run_command(
    images: Path, workspace: Path, config, overrides, rerun, spawn, rerun_pairs, **flags
) -> None:
    """Extract, match, verify with SC-Net and map the IMAGES folder inside WORKSPACE.

    Every stage resumes: a re-run skips the work already done.
    """
    from .config import load_options
    from .pipeline import RunOptions, run
    from .verify import VerifyRun
    from .viz import recording

    as_json, quiet, overwrite = flags.pop("as_json"), flags.pop("quiet"), flags.pop("overwrite")
    device, num_threads = flags.pop("device"), flags.pop("num_threads")
    batch_size = flags.pop("batch_size")
    values = {_RUN_FLAG_KEYS[name]: value for name, value in flags.items()}
    for section in ("extraction", "matching"):
        values[f"{section}.device"] = device
    for section in ("extraction", "matching", "reconstruct"):
        values[f"{section}.num_threads"] = num_threads
    options = load_options(RunOptions, "run", config, overrides, values)
    verify_run = VerifyRun(**given(device=device, batch_size=batch_size))
    with recording(rerun, spawn=spawn, name="scnet-sfm run") as opened:
        report = run(
            images,
            workspace,
            options,
            opened,
            verify_run=verify_run,
            rerun_pairs=rerun_pairs,
            overwrite=overwrite,
            progress=not quiet and not as_json,
        )
    click.echo(json.dumps(report.to_dict(), indent=2) if as_json else report.summary())


# `run` flag -> RunOptions key (section.field); unset flags (None) keep the preset's value.
_RUN_FLAG_KEYS = {
    "camera_model": "extraction.camera_model",
    "single_camera": "extraction.single_camera",
    "camera_params": "extraction.camera_params",
    "max_image_size": "extraction.max_image_size",
    "max_num_features": "extraction.max_num_features",
    "matcher": "matching.method",
    "mutual_nn": "matching.mutual_nn",
    "max_ratio": "matching.max_ratio",
    "max_num_matches": "matching.max_num_matches",
    "overlap": "matching.overlap",
    "quadratic_overlap": "matching.quadratic_overlap",
    **{name: f"verify.{key}" for name, key in _VERIFY_FLAG_KEYS.items()},
    "mapper": "reconstruct.mapper",
    "multiple_models": "reconstruct.multiple_models",
    "refine_intrinsics": "reconstruct.refine_intrinsics",
    "seed": "reconstruct.random_seed",
    "num_threads": "reconstruct.num_threads",
}


@main.group()
def dataset() -> None:
    """Make training pairs files (scnet_sfm.data.dataset layout) from other data."""


@dataset.command("from-colmap")
@click.argument("database", type=click.Path(path_type=Path))
@click.argument("model", type=click.Path(path_type=Path))
@click.argument("output", type=click.Path(path_type=Path))
@click.option("--min-matches", default=8, show_default=True, help="fewer raw matches: skip")
@click.option("--max-pairs", type=int, help="stop after this many pairs (default: all)")
@click.option("--source", help="the pairs' source attr (default: the database's folder name)")
@click.option("--overwrite", is_flag=True, help="replace OUTPUT if it exists")
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON")
@user_errors
def dataset_from_colmap(
    database, model, output, min_matches, max_pairs, source, overwrite, as_json
) -> None:
    """Label the matches of DATABASE with the poses of the sparse MODEL (e.g. sparse/0)."""
    from .data.from_colmap import ExportOptions, export_colmap_pairs

    options = ExportOptions(min_matches, max_pairs, source, overwrite)
    report = export_colmap_pairs(database, model, output, options)
    click.echo(json.dumps(report.to_dict(), indent=2) if as_json else report.summary())


@dataset.command("from-oanet")
@click.argument("src", type=click.Path(path_type=Path))
@click.argument("output", type=click.Path(path_type=Path))
@click.option("--overwrite", is_flag=True, help="replace OUTPUT if it exists")
@user_errors
def dataset_from_oanet(src, output, overwrite) -> None:
    """Convert an OANet YFCC/SUN3D dump (e.g. yfcc-sift-2000-train.hdf5) to OUTPUT."""
    from .data.oanet_hdf5 import convert_oanet

    count = convert_oanet(src, output, overwrite=overwrite)
    click.echo(f"{count} pairs written to {output}")


@dataset.command("render")
@click.argument("output", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--scenes", default=1000, show_default=True, help="scenes to render")
@click.option("--first-scene", default=0, show_default=True, help="index of the first scene")
@click.option("--seed", default=0, show_default=True, help="scene i depends on (seed, i)")
@preset_options("data")
@click.option(
    "--textures",
    multiple=True,
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    help="a folder of texture photos (repeatable; added to the config's texture_dirs)",
)
@click.option("--workers", default=0, show_default=True, help="render processes (0: this one)")
@click.option("--chunk-scenes", default=100, show_default=True, help="scenes per resumable chunk")
@user_errors
def dataset_render(
    output, scenes, first_scene, seed, config, overrides, textures, workers, chunk_scenes
) -> None:
    """Render textured scenes, match them with pycolmap SIFT and label the matches."""
    from .config import preset_path
    from .data.rendered import RenderOptions, write_rendered

    path = preset_path("data", config) if config is not None else None
    options = RenderOptions.from_config(path, textures, list(overrides))
    scene_range = range(first_scene, first_scene + scenes)
    path, count = write_rendered(
        output, scene_range, options, seed, workers, chunk_scenes, progress=True
    )
    click.echo(f"{count} pairs of {scenes} scenes in {path}")


@main.command()
@click.argument("config_name", metavar="CONFIG")
@click.argument("output_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="override one option (dotted key, YAML value); repeatable",
)
@click.option("--resume", is_flag=True, help="continue from the latest checkpoint in OUTPUT_DIR")
@user_errors
def train(config_name: str, output_dir: Path, overrides: tuple[str, ...], resume: bool) -> None:
    """Train SC-Net with CONFIG (a configs/train/ preset by name, or a YAML file).

    Several processes or GPUs: torchrun --nproc_per_node N -m scnet_sfm.cli train ...
    """
    from .config import preset_path
    from .train import TrainConfig
    from .train import train as run_training

    config = TrainConfig.from_yaml(preset_path("train", config_name), list(overrides))
    path = run_training(config, output_dir, resume=resume)
    if int(os.environ.get("RANK", "0")) == 0:  # only rank 0 of a torchrun job reports
        click.echo(f"weights: {path}")


if __name__ == "__main__":
    main()

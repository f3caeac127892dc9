"""Command line: a thin click layer over the public functions of scnet_sfm.

Importing this module loads neither torch nor pycolmap: each command imports what it runs, so
``scnet-sfm --help`` is quick. Every command that has options takes ``--config NAME|PATH`` (a
shipped preset by name, or a YAML file) and ``--set key=value`` (repeatable, dotted keys);
flags override both. Defaults live only in the option dataclasses.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path
from typing import Any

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


def resumable(command):
    """Ctrl-C in a command that resumes says so, instead of click's bare "Aborted!"."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except KeyboardInterrupt:
            click.echo(
                "\nInterrupted: finished work is kept; run the same command again to resume.",
                err=True,
            )
            raise click.exceptions.Exit(130) from None

    return wrapper


def num_threads_option(what: str):
    """``--num-threads`` means the same in every command: 0 is all cores."""
    return click.option("--num-threads", type=click.IntRange(min=0), help=f"{what} (0: all cores)")


def pycolmap_threads(value: int | None) -> int | None:
    # pycolmap's options (ExtractionOptions, ...) write "all cores" as -1.
    return -1 if value == 0 else value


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


@dataclasses.dataclass(frozen=True)
class KeyFlag:
    """A flag that sets one option key; unset (None) it keeps the preset's or dataclass' value.

    ``decl`` is click's (``--mode``, or ``--on/--off`` for a switch); ``type`` its value type.
    """

    decl: str
    key: str
    help: str
    type: Any = None


def key_flags(flags: tuple[KeyFlag, ...], section: str = ""):
    """Add ``flags`` to a command; their values reach it as ``<section>_<key>`` arguments."""

    def decorate(command):
        for flag in reversed(flags):
            name = f"{section}.{flag.key}".strip(".").replace(".", "_")
            kwargs = {"default": None} if "/" in flag.decl else {"type": flag.type}
            command = click.option(flag.decl, name, help=flag.help, **kwargs)(command)
        return command

    return decorate


def pop_key_flags(values: dict, flags: tuple[KeyFlag, ...], section: str = "") -> dict:
    """Remove ``flags``' arguments from ``values``; returns them by dotted option key."""
    keys = [f"{section}.{flag.key}".strip(".") for flag in flags]
    return {key: values.pop(key.replace(".", "_")) for key in keys}


_PATH = click.Path(path_type=Path)
# The decision rule's flags: `verify` sets VerifyOptions keys, `run` its verify section's.
VERIFY_FLAGS = (
    KeyFlag("--weights", "weights", "SC-Net weights (default: shipped)", _PATH),
    KeyFlag(
        "--mode",
        "mode",
        "hybrid: SC-Net prunes, pycolmap's RANSAC decides; threshold: logit > cut",
        click.Choice(["hybrid", "threshold"]),
    ),
    KeyFlag("--logit-threshold", "logit_threshold", "inlier cut (threshold mode)", float),
    KeyFlag("--prune-threshold", "prune_threshold", "keep cut (hybrid mode)", float),
    KeyFlag("--min-inliers", "geometry.min_num_inliers", "fewer inliers: no geometry", int),
    KeyFlag("--max-error", "geometry.max_error_px", "RANSAC error threshold in pixels", float),
    KeyFlag(
        "--max-chance",
        "max_chance_probability",
        "reject a geometry random matches reach this likely (1: off)",
        float,
    ),
    KeyFlag(
        "--cascade/--no-cascade",
        "cascade",
        "decide the pairs one model already explains without the network (on by default)",
    ),
    KeyFlag(
        "--graph/--no-graph",
        "use_graph",
        "then reject the pairs the view graph contradicts and recover rejected ones it "
        "explains (on by default)",
    ),
)
RECONSTRUCT_FLAGS = (
    KeyFlag(
        "--mapper",
        "mapper",
        "pycolmap's incremental or global (GLOMAP) mapper",
        click.Choice(["incremental", "global"]),
    ),
    KeyFlag(
        "--multiple-models/--single-model",
        "multiple_models",
        "map left-over images into more models",
    ),
    KeyFlag(
        "--min-model-size",
        "min_model_size",
        "fewest images of a model after the first (default: the mapper's, 10 or 3)",
        int,
    ),
    KeyFlag(
        "--refine-intrinsics/--fix-intrinsics",
        "refine_intrinsics",
        "refine focal length and distortion (fix them for known intrinsics)",
    ),
    KeyFlag("--seed", "random_seed", "mapper random seed (-1: from the clock)", int),
)
EXTRACTION_FLAGS = (
    KeyFlag("--camera-model", "camera_model", "COLMAP camera model"),
    KeyFlag("--single-camera/--no-single-camera", "single_camera", "one camera for all images"),
    KeyFlag("--camera-params", "camera_params", 'known intrinsics, e.g. "1500,960,540,0"'),
    KeyFlag("--max-image-size", "max_image_size", "longest image side", int),
    KeyFlag("--max-num-features", "max_num_features", "SIFT features per image", int),
)
MATCHING_FLAGS = (
    KeyFlag("--matcher", "method", "pairs to match", click.Choice(["exhaustive", "sequential"])),
    KeyFlag(
        "--mutual-nn/--ratio-test",
        "mutual_nn",
        "mutual nearest neighbours without the ratio test (SC-Net prunes)",
    ),
    KeyFlag("--max-ratio", "max_ratio", "ratio test threshold", float),
    KeyFlag("--max-num-matches", "max_num_matches", "matches per pair", int),
    KeyFlag("--overlap", "overlap", "sequential: following images matched", int),
    KeyFlag(
        "--quadratic-overlap/--no-quadratic-overlap",
        "quadratic_overlap",
        "sequential: also images 2, 4, 8, ... ahead",
    ),
)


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
@key_flags(VERIFY_FLAGS)
@click.option("--device", type=_DEVICE_CHOICE, help="SC-Net's device (auto: CUDA if available)")
@click.option("--batch-size", type=int, help="pairs per transaction (each pair is scored alone)")
@num_threads_option("estimation threads")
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
@click.option(
    "--shard",
    metavar="I/N",
    help="verify only shard I of N into shard files, leave the database as it is (--merge commits)",
)
@click.option("--merge", is_flag=True, help="commit the shard files, then run the view-graph stage")
@click.option(
    "--shard-dir",
    type=click.Path(file_okay=False, path_type=Path),
    help="shard files' folder (default: DATABASE.scnet-sfm-shards)",
)
@user_errors
@resumable
def verify(database: Path, config, overrides, images, rerun, spawn, rerun_pairs, **flags) -> None:
    """Verify the raw matches of a COLMAP DATABASE with SC-Net; write two-view geometries.

    The rule's options and their defaults: `scnet-sfm config verify [PRESET]`.

    Several processes: `torchrun --nproc-per-node N -m scnet_sfm.cli verify DATABASE` (each
    rank verifies a shard, rank 0 commits them and reports; rerun records rank 0's pairs), or
    `--shard I/N` jobs on a scheduler, then `--merge` with the same settings.
    """
    from .config import load_options
    from .verify import Shard, VerifyOptions, VerifyRun, merge_shards, verify_database
    from .verify.distributed import current_ranks
    from .viz import pair_logger, recording

    as_json, merge, shard = flags.pop("as_json"), flags.pop("merge"), flags.pop("shard")
    if merge and shard:
        raise click.UsageError("--merge commits the shards that --shard jobs wrote: give one")
    run = VerifyRun(
        **given(device=flags.pop("device"), batch_size=flags.pop("batch_size")),
        **given(num_threads=flags.pop("num_threads"), output=flags.pop("output")),
        overwrite=flags.pop("overwrite"),
        dry_run=flags.pop("dry_run"),
        backup=not flags.pop("no_backup"),
        progress=not flags.pop("quiet") and not as_json,
        shard=Shard.parse(shard) if shard else None,
        shard_dir=flags.pop("shard_dir"),
    )
    values = pop_key_flags(flags, VERIFY_FLAGS)
    options = load_options(VerifyOptions, "verify", config, overrides, values)
    writer = current_ranks().is_writer
    with (
        recording(
            rerun if writer else None, spawn=spawn and writer, name="scnet-sfm verify"
        ) as opened,
        pair_logger(opened, database, images, max_pairs=rerun_pairs) as on_pair,
    ):
        on_graph = on_pair.graph if on_pair is not None else None
        if merge:
            report = merge_shards(database, options, run, on_graph=on_graph)
        else:
            report = verify_database(database, options, run, on_pair=on_pair, on_graph=on_graph)
    if writer:  # under torchrun, rank 0 reports for the whole job
        click.echo(json.dumps(report.to_dict(), indent=2) if as_json else report.summary())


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
@click.option(
    "--device",
    type=_DEVICE_CHOICE,
    default="auto",
    show_default=True,
    help="SC-Net's device for --weights (auto: CUDA if available)",
)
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


@main.command()
@click.argument("database", type=click.Path(path_type=Path))
@click.argument("images", type=click.Path(path_type=Path))
@click.argument("output", type=click.Path(path_type=Path))
@preset_options("reconstruct")
@key_flags(RECONSTRUCT_FLAGS)
@num_threads_option("CPU threads")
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

    threads = pycolmap_threads(flags.pop("num_threads"))
    values = pop_key_flags(flags, RECONSTRUCT_FLAGS) | {"num_threads": threads}
    options = load_options(ReconstructOptions, "reconstruct", config, overrides, values)
    progress = not quiet and not as_json
    with recording(rerun, spawn=spawn, name="scnet-sfm reconstruct") as opened:
        report = run_reconstruct(
            database, images, output, options, opened, overwrite=overwrite, progress=progress
        )
    click.echo(json.dumps(report.to_dict(), indent=2) if as_json else report.summary())


# `run`'s flags by RunOptions section.
RUN_SECTIONS = {
    "extraction": EXTRACTION_FLAGS,
    "matching": MATCHING_FLAGS,
    "verify": VERIFY_FLAGS,
    "reconstruct": RECONSTRUCT_FLAGS,
}


@main.command("run")
@click.argument("images", type=click.Path(path_type=Path))
@click.argument("workspace", type=click.Path(path_type=Path))
@preset_options("run")
@key_flags(EXTRACTION_FLAGS, "extraction")
@key_flags(MATCHING_FLAGS, "matching")
@key_flags(VERIFY_FLAGS, "verify")
@click.option("--batch-size", type=int, help="pairs per verify transaction")
@key_flags(RECONSTRUCT_FLAGS, "reconstruct")
@click.option(
    "--device",
    type=_DEVICE_CHOICE,
    help="extraction, matching and SC-Net; auto: CUDA where each library has it",
)
@num_threads_option("CPU threads of extraction, matching, verification and mapping")
@click.option(
    "--overwrite",
    is_flag=True,
    help="verify every pair again and map again; redo extraction and matching too where "
    "WORKSPACE was made with other settings",
)
@click.option("--rerun", type=click.Path(path_type=Path), help="write a rerun recording (.rrd)")
@click.option("--spawn", is_flag=True, help="open a rerun viewer (where there is a display)")
@click.option(
    "--rerun-pairs", default=100, show_default=True, help="most pairs logged (a fixed sample)"
)
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
@click.option("--quiet", is_flag=True, help="no progress")
@user_errors
@resumable
def run_command(
    images: Path, workspace: Path, config, overrides, rerun, spawn, rerun_pairs, **flags
) -> None:
    """Extract, match, verify with SC-Net and map the IMAGES folder inside WORKSPACE.

    Every stage resumes: a re-run skips the work already done. A re-run with other settings
    or changed images stops and names them (--overwrite redoes the stages they affect).
    Options: `scnet-sfm config run` prints them with their defaults.
    """
    from .config import load_options
    from .pipeline import RunOptions, run
    from .verify import VerifyRun
    from .viz import recording

    as_json, quiet, overwrite = flags.pop("as_json"), flags.pop("quiet"), flags.pop("overwrite")
    device, num_threads = flags.pop("device"), flags.pop("num_threads")
    values = {}
    for section, section_flags in RUN_SECTIONS.items():
        values |= pop_key_flags(flags, section_flags, section)
    for section in ("extraction", "matching"):
        values[f"{section}.device"] = device
    for section in ("extraction", "matching", "reconstruct"):
        values[f"{section}.num_threads"] = pycolmap_threads(num_threads)
    options = load_options(RunOptions, "run", config, overrides, values)
    verify_run = VerifyRun(
        **given(device=device, batch_size=flags.pop("batch_size"), num_threads=num_threads)
    )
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


@main.command("demo")
@click.argument("workspace", type=click.Path(file_okay=False, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
@click.option("--quiet", is_flag=True, help="no progress")
@user_errors
@resumable
def demo_command(workspace: Path, as_json: bool, quiet: bool) -> None:
    """Render a small scene with known cameras into WORKSPACE and run the whole chain on it.

    No download and no data needed: prints the registered images and their pose error
    against the true cameras, and writes WORKSPACE/demo.rrd (`rerun WORKSPACE/demo.rrd`).
    """
    from .demo import demo

    report = demo(workspace, progress=not quiet and not as_json)
    click.echo(json.dumps(report.to_dict(), indent=2) if as_json else report.summary())


# Option classes by preset kind, for `scnet-sfm config` (module, class).
_OPTION_CLASSES = {
    "run": ("pipeline", "RunOptions"),
    "verify": ("verify", "VerifyOptions"),
    "reconstruct": ("reconstruct", "ReconstructOptions"),
    "evaluate": ("evaluate", "EvaluateOptions"),
    "data": ("data.rendered", "RenderOptions"),
    "train": ("train", "TrainConfig"),
    "model": ("model.scnet", "SCNetConfig"),
}


@main.command("config")
@click.argument("kind", type=click.Choice(sorted(_OPTION_CLASSES)))
@click.argument("preset", required=False)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="override one option (dotted key, YAML value); repeatable",
)
@user_errors
def config_command(kind: str, preset: str | None, overrides: tuple[str, ...]) -> None:
    """Print the options of KIND, as a PRESET (name or YAML path) and --set make them.

    Without PRESET: the defaults. The output is itself a valid YAML preset.
    """
    import importlib

    import yaml

    from .config import load_options, plain, presets

    module, name = _OPTION_CLASSES[kind]
    cls = getattr(importlib.import_module(f".{module}", __package__), name)
    options = load_options(cls, kind, preset, overrides)
    names = ", ".join(presets(kind)) or "none"
    click.echo(f"# {kind} options{f' ({preset})' if preset else ' (defaults)'}; presets: {names}")
    click.echo(yaml.safe_dump(plain(options), sort_keys=False).rstrip())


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

"""Train scnet-small weights in stages, then optionally install them into the package.

    nice -n 10 python pipelines/train_small.py outputs/train_small \
        configs/train/small_synthetic.yaml [configs/train/small_unknown_focal.yaml ...] \
        --install scnet_sfm/model/weights/scnet-small.safetensors

The shipped weights are stage 1 alone (``small_synthetic.yaml``); the stage-2 configs are
candidates measured in the model card (docs/training.md).

Stage i trains into ``OUTPUT_DIR/<i>-<config name>``; every stage after the first starts from
the final weights of the stage before it (its ``init_weights`` is replaced by them), so the
chain never reads the package's weights it is about to replace. ``--resume`` continues an
interrupted chain; finished stages are kept as they are. The final weights carry the last
stage's training metadata (steps, wall time, data, validation F and mAP), written by
``scnet_sfm.train``; installing copies them unchanged after checking that they load.
"""

from __future__ import annotations

from pathlib import Path

import click

from scnet_sfm.errors import ScnetError
from scnet_sfm.model.weights import install_weights, read_metadata
from scnet_sfm.train import TrainConfig, train


def train_stages(
    output_dir: Path, config_paths: list[Path], overrides: list[str], resume: bool
) -> Path:
    """Train every stage in order; returns the last stage's weights."""
    weights = None
    for index, config_path in enumerate(config_paths, start=1):
        stage_overrides = list(overrides)
        if weights is not None:
            stage_overrides.append(f"init_weights={weights}")
        config = TrainConfig.from_yaml(config_path, stage_overrides)
        stage_dir = output_dir / f"{index}-{config_path.stem}"
        click.echo(f"stage {index}/{len(config_paths)}: {config_path} -> {stage_dir}")
        weights = train(config, stage_dir, resume=resume)
    return weights


@click.command()
@click.argument("output_dir", type=click.Path(file_okay=False, path_type=Path))
@click.argument(
    "config_paths", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path)
)
@click.option("--resume", is_flag=True, help="Continue the chain in OUTPUT_DIR.")
@click.option(
    "--install",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Copy the final weights here (e.g. the package's scnet-small.safetensors).",
)
@click.option("--set", "overrides", multiple=True, help="Override a key of every stage: a.b=value.")
def main(output_dir, config_paths, resume, install, overrides) -> None:
    try:
        weights = train_stages(output_dir, list(config_paths), list(overrides), resume)
        if install is not None:
            install_weights(weights, install)
    except ScnetError as error:
        raise click.ClickException(str(error)) from None
    metadata = read_metadata(weights)
    summary = {
        k: metadata[k]
        for k in ("steps", "wall_time_s", "val_f_score_of_means", "val_map20")
        if k in metadata
    }
    click.echo(f"weights: {weights} {summary}" + (f", installed to {install}" if install else ""))


if __name__ == "__main__":
    main()

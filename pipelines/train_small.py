"""Train the shipped scnet-small weights, then optionally install them into the package.

    nice -n 10 python pipelines/train_small.py configs/train/small_synthetic.yaml \
        outputs/train_small --install scnet_sfm/model/weights/scnet-small.safetensors

``--resume`` continues an interrupted run; on a finished run it only (re)installs. The final
weights carry the training metadata (steps, wall time, data, validation F and mAP), written
by ``scnet_sfm.train``; installing copies them unchanged after checking that they load.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import click

from scnet_sfm.config import ConfigError
from scnet_sfm.data.dataset import DataError
from scnet_sfm.model.weights import WeightsError, load_weights, read_metadata
from scnet_sfm.train import TrainConfig, train


@click.command()
@click.argument("config_path", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("output_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--resume", is_flag=True, help="Continue the run in OUTPUT_DIR.")
@click.option(
    "--install",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Copy the final weights here (e.g. the package's scnet-small.safetensors).",
)
@click.option("--set", "overrides", multiple=True, help="Override a config key: a.b=value.")
def main(config_path, output_dir, resume, install, overrides) -> None:
    try:
        config = TrainConfig.from_yaml(config_path, list(overrides))
        weights = train(config, output_dir, resume=resume)
        if install is not None:
            load_weights(weights)  # never install a file the package could not load
            install.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(weights, install)
    except (ConfigError, DataError, WeightsError) as error:
        raise click.ClickException(str(error)) from None
    metadata = read_metadata(weights)
    summary = {
        k: metadata[k] for k in ("steps", "wall_time_s", "val_f1", "val_map20") if k in metadata
    }
    click.echo(f"weights: {weights} {summary}" + (f", installed to {install}" if install else ""))


if __name__ == "__main__":
    main()

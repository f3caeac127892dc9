"""Render training scenes, fine-tune SC-Net on them, plot the curves, install the weights.

    nice -n 5 python pipelines/train_rendered.py configs/train/rendered.yaml \
        --out outputs/train_rendered --data-dir outputs/rendered \
        --textures TEXTURES_DIR --textures ... \
        --install scnet_sfm/model/weights/scnet-small.safetensors

1. ``DATA_DIR/val.h5`` and ``DATA_DIR/train.h5``: ``--val-scenes`` and ``--train-scenes``
   rendered scenes (scnet_sfm.data.rendered, options from ``--render-config``), from two seeds
   so that validation scenes are never trained on. Kept when they exist with the same settings
   (also when made beforehand with ``scnet-sfm dataset render``); chunked, so an interrupted
   rendering resumes.
2. ``OUT/data/train_mix.h5``: the rendered training pairs and ``--synthetic-pairs`` generated
   ones (``data.synthetic.pairs`` of the config, a seed stream of their own). Rendered pairs
   at 640 x 480 have a few hundred matches; the generated ones keep large N (up to 2000, as
   1536 px photos give) in the mix, so the weights do not forget them.
3. The validation of the config's ``init_weights`` before training (step 0 of the curves).
4. ``scnet_sfm.train`` in ``OUT/train`` (``--resume`` continues it), validated on the rendered
   validation scenes.
5. ``OUT/training_curve.png``, ``OUT/report.json``; with ``--install``, the final weights are
   copied into place after checking that they load.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import click

from scnet_sfm.data.dataset import concatenate_pairs, read_file_attrs, synthetic_file
from scnet_sfm.data.rendered import RenderOptions, write_rendered
from scnet_sfm.errors import DataError, ScnetError
from scnet_sfm.model.weights import install_weights
from scnet_sfm.train import (
    TrainConfig,
    fit,
    format_scores,
    plot_training_curves,
    validate_weights,
)

TRAIN_SEED, VAL_SEED = 0, 1
# scnet_sfm.train draws its own synthetic splits from seed and seed + 1.
SYNTHETIC_SEED_OFFSET = 2


def render_splits(data_dir: Path, options: RenderOptions, scenes: dict, workers: int) -> dict:
    """{split: pairs file} for "train" and "val", rendered if not there yet."""
    files = {}
    for split, seed in (("val", VAL_SEED), ("train", TRAIN_SEED)):
        path, count = write_rendered(
            data_dir / f"{split}.h5", range(scenes[split]), options, seed, workers, progress=True
        )
        click.echo(f"{split}: {count} pairs of {scenes[split]} scenes in {path}")
        files[split] = path
    return files


def training_file(out: Path, rendered: Path, config: TrainConfig, synthetic_pairs: int) -> Path:
    """The rendered pairs plus generated ones in one file (the rendered file alone for 0)."""
    if synthetic_pairs == 0:
        return rendered
    seed = config.seed + SYNTHETIC_SEED_OFFSET
    synthetic = synthetic_file(
        out / "data" / "synthetic.h5", synthetic_pairs, config.data.synthetic.pairs, seed
    )
    mix = out / "data" / "train_mix.h5"
    generator = json.dumps(
        {
            "rendered": read_file_attrs(rendered)["generator"],
            "synthetic": read_file_attrs(synthetic)["generator"],
        }
    )
    if mix.exists():
        if read_file_attrs(mix).get("generator") != generator:
            raise DataError(f"{mix} mixes other files; remove {out / 'data'} to make it again")
        return mix
    count = concatenate_pairs(mix, [rendered, synthetic], attrs={"generator": generator})
    click.echo(f"training pairs: {count} in {mix}")
    return mix


@click.command()
@click.argument("config_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option(
    "--data-dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("outputs/rendered"),
    show_default=True,
    help="where the rendered pairs files are (or go)",
)
@click.option(
    "--render-config",
    type=click.Path(dir_okay=False, exists=True, path_type=Path),
    default=Path("configs/data/rendered.yaml"),
    show_default=True,
)
@click.option(
    "--textures",
    multiple=True,
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    help="a folder of texture photos (repeatable)",
)
@click.option("--train-scenes", default=2000, show_default=True)
@click.option("--val-scenes", default=120, show_default=True)
@click.option("--synthetic-pairs", default=2500, show_default=True, help="generated pairs mixed in")
@click.option("--workers", default=2, show_default=True, help="render processes")
@click.option("--resume", is_flag=True, help="continue the training run in OUT/train")
@click.option("--install", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--set", "overrides", multiple=True, help="override a config key: a.b=value")
def main(
    config_path,
    out,
    data_dir,
    render_config,
    textures,
    train_scenes,
    val_scenes,
    synthetic_pairs,
    workers,
    resume,
    install,
    overrides,
) -> None:
    """Rendered pairs, the initial validation, training, curves and (optionally) install."""
    try:
        config = TrainConfig.for_fine_tuning(config_path, list(overrides))
        options = RenderOptions.from_config(render_config, textures)
        scenes = {"train": train_scenes, "val": val_scenes}
        files = render_splits(data_dir, options, scenes, workers)
        train_file = training_file(out, files["train"], config, synthetic_pairs)
        data = dataclasses.replace(config.data, train=str(train_file), val=str(files["val"]))
        config = dataclasses.replace(config, data=data)
        initial = validate_weights(config, config.init_weights)
        result = fit(config, out / "train", resume=resume)
        weights = result.weights_path
        if install is not None:
            install_weights(weights, install)
    except ScnetError as error:
        raise click.ClickException(str(error)) from None
    metrics = out / "train" / "metrics.jsonl"
    final = result.metrics  # the last validation
    figure = plot_training_curves(metrics, initial, out / "training_curve.png", "rendered scenes")
    report = {"initial_validation": initial, "final_validation": final, "weights": str(weights)}
    (out / "report.json").write_text(json.dumps(report, indent=1))
    click.echo(f"initial: {format_scores(initial)}")
    click.echo(f"final:   {format_scores(final)}")
    click.echo(
        f"weights: {weights}; curves: {figure}" + (f"; installed: {install}" if install else "")
    )


if __name__ == "__main__":
    main()

"""SC-Net as a classifier of raw matches, for the model card (docs/training.md): the paper's
Fig. 4 measure and the share of matches that verify's cut keeps.

    nice python pipelines/logit_sweep.py \
        --scene fountain-mnn=RAW.db:strecha/fountain-P11/gt.json \
        --scene sacre_coeur-mnn=RAW.db:SCENE/sparse/0 \
        --weights scnet_sfm/model/weights/scnet-small.safetensors --weights NEW.safetensors \
        [--output table.md]

Ground truth is a ``gt.json`` (Strecha, rendered scenes) or a sparse model folder (pseudo
ground truth), as ``scnet-sfm evaluate --gt`` reads it. Per scene and weights, over the pairs
with ground-truth overlap: the best mean per-pair F of ``logit > t`` over the sweep's
thresholds and its ``t``, the F at ``logit > 0`` (the paper's rule), and, pooled over every
scored pair, the share of raw matches above ``VerifyOptions.prune_threshold`` (what the uniformly
sampled guided model searches) next to the share that are true.
"""

import zlib  # noqa: F401  (before pycolmap; see scnet_sfm/__init__.py)
from pathlib import Path

import click
import numpy as np

from scnet_sfm import colmap
from scnet_sfm import evaluate as ev
from scnet_sfm.device import DEVICES
from scnet_sfm.errors import ScnetError
from scnet_sfm.train.checkpoints import weights_label
from scnet_sfm.verify import VerifyOptions

HEADER = (
    "| scene | weights | best mean F | at logit > | F at logit > 0 | matches kept at the prune cut"
    " | true matches |\n|---|---|---|---|---|---|---|"
)


def sweep_row(scene: str, raw: Path, gt_path: Path, weights: Path, device: str) -> str:
    """One table row: ``weights`` scored on every raw pair of ``raw``."""
    gt = ev.load_ground_truth(gt_path)
    with colmap.open_read_only(raw) as reader:
        truths = ev.label_pairs(reader, gt, ev.EvaluateOptions())
    logits = ev.score_raw_matches(raw, weights, device)
    sweep = ev.sweep_logit_threshold(truths, logits)
    best = int(np.argmax(sweep.mean_pair_f_score))
    at_zero = sweep.thresholds.index(0.0)
    scored = [pair_id for pair_id in logits if pair_id in truths]
    cut = VerifyOptions().prune_threshold
    kept = sum(int((logits[p] > cut).sum()) for p in scored)
    true = sum(int(truths[p].labels.sum()) for p in scored)
    total = sum(len(logits[p]) for p in scored)
    return (
        f"| {scene} | {weights_label(weights)} | {sweep.mean_pair_f_score[best]:.3f} | "
        f"{sweep.thresholds[best]:g} | {sweep.mean_pair_f_score[at_zero]:.3f} | "
        f"{100 * kept / total:.0f} % | {100 * true / total:.0f} % |"
    )


def parse_scene(text: str) -> tuple[str, Path, Path]:
    """``NAME=RAW.db:GT`` -> (name, raw database, ground truth)."""
    name, sep, paths = text.partition("=")
    raw, sep2, gt = paths.rpartition(":")
    if not (sep and sep2 and name and raw and gt):
        raise click.BadParameter(f"expected NAME=RAW.db:GT, got {text!r}")
    return name, Path(raw), Path(gt)


WEIGHTS_FILE = click.Path(dir_okay=False, exists=True, path_type=Path)


@click.command()
@click.option("--scene", "scenes", multiple=True, required=True, help="NAME=RAW.db:GT")
@click.option("--weights", multiple=True, required=True, type=WEIGHTS_FILE, help="repeatable")
@click.option("--device", type=click.Choice(DEVICES), default="auto", show_default=True)
@click.option("--output", type=click.Path(dir_okay=False, path_type=Path), default=None)
def main(scenes, weights, device, output) -> None:
    labels = [weights_label(path) for path in weights]
    if len(set(labels)) != len(labels):
        raise click.ClickException(f"weights need distinct names, got {labels}")
    try:
        rows = [
            sweep_row(name, raw, gt, path, device)
            for name, raw, gt in map(parse_scene, scenes)
            for path in weights
        ]
    except ScnetError as error:
        raise click.ClickException(str(error)) from None
    table = "\n".join([HEADER, *rows])
    click.echo(table)
    if output is not None:
        output.write_text(table + "\n")


if __name__ == "__main__":
    main()

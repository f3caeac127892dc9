"""Draw rendered training scenes and one labelled pair (the figure of docs/training.md).

    python pipelines/show_rendered.py docs/images/rendered.jpg \
        --textures TEXTURES_DIR --textures ...

Top rows: the views of ``--scenes`` scenes (one row each). Bottom: one pair's SIFT matches,
green where the label is inlier (epipolar distance < 1e-4), red where the exact
correspondence proves the match wrong, orange for the other outliers.
"""

from __future__ import annotations

from pathlib import Path

import click
import cv2
import numpy as np

from scnet_sfm.data.rendered import (
    WRONG_MATCH_DISTANCE,
    RenderOptions,
    SiftPipeline,
    label_matches,
    load_textures,
    render_scene,
)

GREEN, RED, ORANGE = (0, 200, 0), (0, 0, 255), (0, 160, 255)


def labelled_pair(rng, textures, options: RenderOptions, pipeline: SiftPipeline) -> np.ndarray:
    """Two views side by side with their mutual nearest-neighbour matches drawn by label."""
    views, photos, renderings = render_scene(rng, textures, options)
    first, second = pipeline.extract(photos[0]), pipeline.extract(photos[1])
    matches = pipeline.match(first, second, mutual_nn=True)
    x1, x2 = first.xy[matches[:, 0]], second.xy[matches[:, 1]]
    distances, *_ = label_matches(x1, x2, views[0], views[1], renderings[:2], options)
    canvas = cv2.cvtColor(np.hstack(photos[:2]), cv2.COLOR_GRAY2BGR)
    offset = np.array([photos[0].shape[1], 0])
    for a, b, distance in zip(x1, x2, distances, strict=True):
        color = GREEN if distance < 1e-4 else RED if distance == WRONG_MATCH_DISTANCE else ORANGE
        cv2.line(canvas, tuple(np.int32(a)), tuple(np.int32(b + offset)), color, 1, cv2.LINE_AA)
    return canvas


@click.command()
@click.argument("output", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--render-config",
    type=click.Path(dir_okay=False, exists=True, path_type=Path),
    default=Path("configs/data/rendered.yaml"),
    show_default=True,
)
@click.option("--textures", multiple=True, type=click.Path(file_okay=False, exists=True))
@click.option("--scenes", default=3, show_default=True)
@click.option("--seed", default=1, show_default=True)
def main(output, render_config, textures, scenes, seed) -> None:
    options = RenderOptions.from_config(render_config, textures)
    textures = load_textures(options)
    rows = []
    for index in range(scenes):
        _, photos, _ = render_scene(np.random.default_rng([seed, index]), textures, options)
        rows.append(cv2.cvtColor(np.hstack(photos[:2]), cv2.COLOR_GRAY2BGR))
    pair = labelled_pair(
        np.random.default_rng([seed, scenes]), textures, options, SiftPipeline(options)
    )
    figure = np.vstack([*rows, pair])
    figure = cv2.resize(figure, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    output.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(output), figure, [cv2.IMWRITE_JPEG_QUALITY, 85])
    click.echo(f"{output}: {scenes} scenes and one labelled pair")


if __name__ == "__main__":
    main()

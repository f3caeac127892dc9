"""Rendered scenes as folders a user's tools read: ``images/*.png`` and ``gt.json`` (per image
``K``, world-to-camera ``R``, ``t``, ``width``, ``height``: what ``scnet-sfm evaluate --gt``
reads)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from .rendered import Patch, Rendering, RenderOptions, View, photograph

IMAGES_NAME = "images"
GT_NAME = "gt.json"


def write_views(
    folder: Path,
    patches: list[Patch],
    views: Sequence[View],
    names: Sequence[str],
    render: RenderOptions,
    rng: np.random.Generator,
) -> list[Rendering]:
    """Render each view under its own light, as a camera records it, into ``folder/images``,
    then the cameras into ``folder/gt.json`` (written last: its presence says the scene is
    complete). Returns the renderings (surfaces and depths, for labels)."""
    (folder / IMAGES_NAME).mkdir(parents=True, exist_ok=True)
    renderings = []
    for name, view in zip(names, views, strict=True):
        photo, rendering = photograph(rng, patches, view, render, rng.normal(size=3))
        cv2.imwrite(str(folder / IMAGES_NAME / name), photo)
        renderings.append(rendering)
    width, height = render.image_size
    truth = {
        name: {
            "K": view.K.tolist(),
            "R": view.R.tolist(),
            "t": view.t.tolist(),
            "width": width,
            "height": height,
        }
        for name, view in zip(names, views, strict=True)
    }
    (folder / GT_NAME).write_text(json.dumps(truth, indent=1))
    return renderings

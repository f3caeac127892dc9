"""Repeated-structure scenes whose every true and false pair is known.

A building stands alone: a box whose front and back walls carry the same photo, and whose two
side walls carry other photos. Cameras stand on a ring around it and look at its centre. A
view of the front and a view of the back see the same picture, so SIFT matches them well and
consistently with one homography, and every such match is wrong: these are the doppelganger
pairs that pairwise verification accepts and multi-view verification must remove. Views of
neighbouring walls overlap truly through the corners between them, so the ring closes.

``write_scene(folder, options)`` renders the views with :mod:`scnet_sfm.data.rendered`'s
renderer and writes ``images/*.png``, ``gt.json`` (per image ``K``, world-to-camera ``R``,
``t``, ``width``, ``height``: what ``scnet-sfm evaluate --gt`` reads) and ``pairs.json`` (the
image pairs that truly overlap). A pair truly overlaps when a share of one view's surface
pixels is seen, unoccluded, by the other (exact transfer through the renderer's depth).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from itertools import combinations
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from .rendered import (
    Patch,
    Rendering,
    RenderOptions,
    View,
    load_textures,
    transfer_errors,
)
from .scene_folder import IMAGES_NAME, write_views

PAIRS_NAME = "pairs.json"
# Pixels sampled per view to measure co-visibility (a grid; exact transfer is per pixel).
_COVISIBILITY_STRIDE = 8


@dataclass(frozen=True)
class SceneOptions:
    """One repeated-structure scene.

    Attributes:
        num_views: cameras on the ring, evenly spaced in angle (plus jitter).
        image_size: (width, height) of every view.
        horizontal_fov_deg: field of view of every camera.
        building_size: (width, height, depth) of the building, in scene units.
        ring_radius: distance of the cameras from the building's centre.
        angle_jitter_deg: random change of each camera's angle on the ring.
        aim_jitter: each camera looks at a point this far (at most, per axis) from the
            building's centre. Cameras that all aim at one point leave the focal length
            unobservable from the F matrices (view-graph calibration needs it).
        min_covisible_fraction: a pair truly overlaps when at least this share of either
            view's surface pixels is seen by the other.
        seed: the scene's textures, jitter and photometric changes depend on it alone.
        render: photometric ranges and textures (:class:`RenderOptions`).
    """

    num_views: int = 16
    image_size: tuple[int, int] = (640, 480)
    horizontal_fov_deg: float = 60.0
    building_size: tuple[float, float, float] = (8.0, 5.0, 8.0)
    ring_radius: float = 13.0
    angle_jitter_deg: float = 4.0
    aim_jitter: float = 2.0
    min_covisible_fraction: float = 0.05
    seed: int = 0
    render: RenderOptions = field(default_factory=RenderOptions)

    def __post_init__(self) -> None:
        if self.num_views < 4:
            raise ConfigError(f"num_views must be at least 4, got {self.num_views}")
        if self.ring_radius <= max(self.building_size[0], self.building_size[2]) / 2 * 1.5:
            raise ConfigError("ring_radius must keep the cameras well outside the building")


@dataclass(frozen=True)
class Scene:
    """What :func:`write_scene` wrote: the image names, their views and the true pairs."""

    folder: Path
    names: tuple[str, ...]
    views: tuple[View, ...]
    true_pairs: frozenset[tuple[str, str]]

    @property
    def image_dir(self) -> Path:
        return self.folder / IMAGES_NAME

    def is_true_pair(self, name1: str, name2: str) -> bool:
        return tuple(sorted((name1, name2))) in self.true_pairs


def building(textures: list[np.ndarray], options: SceneOptions, rng) -> list[Patch]:
    """Four walls around the origin (y points down, the ground at y = height / 2); front
    (+z) and back (-z) share one texture, the sides get two others."""
    width, height, depth = options.building_size
    front, left, right = (textures[i] for i in rng.choice(len(textures), 3, replace=False))
    down = np.array([0.0, height, 0.0])
    top = -down / 2
    walls = [  # (origin corner, horizontal edge, texture), each seen from outside
        (np.array([-width / 2, 0, depth / 2]), np.array([width, 0, 0]), front),
        (np.array([width / 2, 0, -depth / 2]), np.array([-width, 0, 0]), front),
        (np.array([width / 2, 0, depth / 2]), np.array([0, 0, -depth]), right),
        (np.array([-width / 2, 0, -depth / 2]), np.array([0, 0, depth]), left),
    ]
    return [Patch(origin + top, edge, down, texture) for origin, edge, texture in walls]


def ring_views(options: SceneOptions, rng) -> list[View]:
    """Cameras on a horizontal ring, each looking at a point near the building's centre."""
    width, height = options.image_size
    focal = width / 2 / math.tan(math.radians(options.horizontal_fov_deg) / 2)
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    views = []
    for index in range(options.num_views):
        jitter = rng.uniform(-1, 1) * options.angle_jitter_deg
        angle = math.radians(360.0 * index / options.num_views + jitter)
        center = options.ring_radius * np.array([math.sin(angle), 0.0, math.cos(angle)])
        target = rng.uniform(-1, 1, size=3) * options.aim_jitter * np.array([1.0, 0.5, 1.0])
        forward = (target - center) / np.linalg.norm(target - center)
        right = np.cross(np.array([0.0, 1.0, 0.0]), forward)
        right /= np.linalg.norm(right)
        rotation = np.stack([right, np.cross(forward, right), forward])
        views.append(View(K, rotation, -rotation @ center))
    return views


def covisible_fraction(view1: View, rendering1: Rendering, view2: View, rendering2) -> float:
    """Share of view 1's surface pixels (on a grid) that view 2 sees unoccluded."""
    height, width = rendering1.surface.shape
    cols, rows = np.meshgrid(
        np.arange(0, width, _COVISIBILITY_STRIDE) + 0.5,
        np.arange(0, height, _COVISIBILITY_STRIDE) + 0.5,
    )
    grid = np.c_[cols.ravel(), rows.ravel()]
    errors = transfer_errors(grid, view1, rendering1, view2, rendering2, grid)
    on_surface = ~np.isnan(errors)
    return float(np.isfinite(errors[on_surface]).mean()) if on_surface.any() else 0.0


def write_scene(folder: str | Path, options: SceneOptions | None = None) -> Scene:
    """Render the scene into ``folder`` (images, gt.json, pairs.json) and return it."""
    options = options or SceneOptions()
    folder = Path(folder)
    rng = np.random.default_rng(options.seed)
    render = replace(options.render, image_size=options.image_size)
    patches = building(load_textures(render), options, rng)
    views = ring_views(options, rng)
    names = tuple(f"view_{index:03d}.png" for index in range(len(views)))
    renderings = write_views(folder, patches, views, names, render, rng)
    true_pairs = frozenset(
        (names[i], names[j])
        for i, j in combinations(range(len(views)), 2)
        if max(
            covisible_fraction(views[i], renderings[i], views[j], renderings[j]),
            covisible_fraction(views[j], renderings[j], views[i], renderings[i]),
        )
        >= options.min_covisible_fraction
    )
    (folder / PAIRS_NAME).write_text(json.dumps(sorted(true_pairs), indent=1))
    return Scene(folder, names, tuple(views), true_pairs)

"""Repeated-structure scenes whose every true and false pair is known.

Two layouts. The ring (:class:`SceneOptions`): a building stands on a tiled ground among a
few small boxes: its front and back walls carry the same photo, its two side walls other
photos, and every ground tile and box face its own crop. Cameras stand on a ring around it,
above its roofline, and look down at its foot. A view of the front and a view of the back see
the same picture, so SIFT matches them well and consistently with one homography, and those
matches are wrong: these are the doppelganger pairs that pairwise verification accepts and
multi-view verification must remove. Such a pair may still share some ground (a view from
above sees the ground beyond the building), a true minority its pairwise model outvotes.
Neighbouring views overlap truly, through the walls, the ground and the boxes, so the ring
closes; the ground and the boxes give every pair structure off the walls' planes, without
which neither of pycolmap's mappers reconstructs the ring even from its true pairs alone
(docs/verification.md).

The street (:class:`StreetOptions`): a row of bays along one facade, the upper part of every
bay one photo (its windows), the lower part its own (a shop front), tiled ground and boxes in
front, and cameras walking along the street, facing the facade. Views far apart see the same
windows in different bays, and pycolmap verifies such a pair with one homography: its pose
may be the true rotation with a translation some bays off, which no test of rotations can see,
or the homography's other pose, turned alike for all such pairs (docs/verification.md). Views
near each other overlap truly, though some of their window matches are shifted too.

``write_scene(folder, options)`` renders either layout's views with
:mod:`scnet_sfm.data.rendered`'s renderer and writes ``images/*.png``, ``gt.json`` (per image
``K``, world-to-camera ``R``, ``t``, ``width``, ``height``: what ``scnet-sfm evaluate --gt``
reads) and ``pairs.json`` (the image pairs that truly overlap). A pair truly overlaps when a
share of one view's surface pixels is seen, unoccluded, by the other (exact transfer through
the renderer's depth).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from itertools import combinations
from pathlib import Path

import numpy as np

from ..epipolar import rotation_from_axis_angle
from ..errors import ConfigError
from .rendered import (
    Patch,
    Rendering,
    RenderOptions,
    View,
    box_faces,
    intrinsics,
    load_textures,
    look_at,
    photograph,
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
        camera_height: height of the ring above the ground (above the building's roofline
            when larger than its height: the views then see the ground beyond it).
        aim_height: height above the ground of the point the cameras look at.
        ground_tiles: the ground is a square of ground_tiles x ground_tiles tiles out to the
            ring (0: no ground).
        num_clutter_boxes: small boxes on the ground between the building and the ring.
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
    camera_height: float = 7.0
    aim_height: float = 1.25
    ground_tiles: int = 4
    num_clutter_boxes: int = 6
    seed: int = 0
    render: RenderOptions = field(default_factory=RenderOptions)

    @property
    def ground_y(self) -> float:
        """The ground's y (y points down; the building's centre is the origin)."""
        return self.building_size[1] / 2

    def __post_init__(self) -> None:
        if self.num_views < 4:
            raise ConfigError(f"num_views must be at least 4, got {self.num_views}")
        if self.ring_radius <= max(self.building_size[0], self.building_size[2]) / 2 * 1.5:
            raise ConfigError("ring_radius must keep the cameras well outside the building")
        if self.camera_height <= 0:
            raise ConfigError(f"camera_height must be above the ground, got {self.camera_height}")
        if self.ground_tiles < 0 or self.num_clutter_boxes < 0:
            raise ConfigError("ground_tiles and num_clutter_boxes must be >= 0")


@dataclass(frozen=True)
class StreetOptions:
    """One street of repeated facades.

    Attributes:
        num_views: cameras along the street, evenly spaced (plus jitter), from the first
            bay's centre to the last's.
        image_size: (width, height) of every view.
        horizontal_fov_deg: field of view of every camera.
        num_bays: bays along the facade.
        bay_size: (width, height) of a bay, in scene units.
        shop_share: the lower share of each bay's height that has a picture of its own.
        street_distance: distance of the cameras from the facade.
        camera_height: height of the cameras above the ground.
        aim_height: height on the facade the cameras look at.
        position_jitter: random change of a camera's place along the street, its height
            (half of it) and its distance from the facade (three times it), at most.
        yaw_jitter_deg: random turn of each camera left or right of facing the facade.
        num_clutter_boxes: small boxes on the ground between the facade and the cameras.
        min_covisible_fraction: a pair truly overlaps when at least this share of either
            view's surface pixels is seen by the other.
        seed: the scene's textures, jitter and photometric changes depend on it alone.
        render: photometric ranges and textures (:class:`RenderOptions`).
    """

    num_views: int = 20
    image_size: tuple[int, int] = (640, 480)
    horizontal_fov_deg: float = 60.0
    num_bays: int = 8
    bay_size: tuple[float, float] = (4.0, 6.0)
    shop_share: float = 0.5
    street_distance: float = 9.0
    camera_height: float = 2.0
    aim_height: float = 1.8
    position_jitter: float = 0.3
    yaw_jitter_deg: float = 12.0
    num_clutter_boxes: int = 12
    min_covisible_fraction: float = 0.05
    seed: int = 0
    render: RenderOptions = field(default_factory=RenderOptions)

    def __post_init__(self) -> None:
        if self.num_views < 2 or self.num_bays < 2:
            raise ConfigError("a street needs at least 2 views and 2 bays")
        if not 0.0 <= self.shop_share < 1.0:
            raise ConfigError(f"shop_share must be in [0, 1), got {self.shop_share}")
        if self.street_distance <= 3 * self.position_jitter + 1.0:
            raise ConfigError("street_distance must keep the cameras well off the facade")
        if self.camera_height <= self.position_jitter / 2 or self.num_clutter_boxes < 0:
            raise ConfigError("camera_height must stay above the ground, num_clutter_boxes >= 0")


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


def _crop(textures: list[np.ndarray], rng) -> np.ndarray:
    """A random crop of at least half of each side of a random texture, turned by a multiple
    of 90 degrees: every tile and box face its own picture."""
    texture = textures[rng.integers(len(textures))]
    height, width = texture.shape
    rows, cols = (int(rng.uniform(0.5, 1.0) * n) for n in (height, width))
    row, col = rng.integers(height - rows + 1), rng.integers(width - cols + 1)
    return np.ascontiguousarray(
        np.rot90(texture[row : row + rows, col : col + cols], rng.integers(4))
    )


def _turned_box(textures: list[np.ndarray], centre: np.ndarray, half: np.ndarray, rng):
    """A box on the ground turned about the vertical by a random angle, each face its own
    crop."""
    turn = rotation_from_axis_angle(np.array([0.0, rng.uniform(-math.pi, math.pi), 0.0]))
    return box_faces(centre, turn, half, lambda: _crop(textures, rng))


def ground(textures: list[np.ndarray], options: SceneOptions, rng) -> list[Patch]:
    """A square of tiles under the building and the cameras, each tile a different crop: the
    surface across the walls' planes that makes a pair's geometry more than a homography."""
    ground_y = options.ground_y
    tiles = options.ground_tiles
    if not tiles:
        return []
    side = 2 * options.ring_radius / tiles
    patches = []
    for row in range(tiles):
        for col in range(tiles):
            corner = np.array(
                [-options.ring_radius + col * side, ground_y, -options.ring_radius + row * side]
            )
            texture = _crop(textures, rng)
            patches.append(
                Patch(corner, np.array([side, 0.0, 0.0]), np.array([0.0, 0.0, side]), texture)
            )
    return patches


def clutter(textures: list[np.ndarray], options: SceneOptions, rng) -> list[Patch]:
    """Small boxes on the ground between the building and the ring, each face its own crop:
    structure at other depths than the walls, seen by the few views near it."""
    ground_y = options.ground_y
    inner = max(options.building_size[0], options.building_size[2]) / 2 * 1.5
    patches = []
    for index in range(options.num_clutter_boxes):
        angle = 2 * math.pi * (index + rng.uniform(0.2, 0.8)) / options.num_clutter_boxes
        radius = rng.uniform(inner, (inner + options.ring_radius) / 2)
        half = rng.uniform(0.4, 0.9, size=3)
        centre = np.array([radius * math.sin(angle), ground_y - half[1], radius * math.cos(angle)])
        patches += _turned_box(textures, centre, half, rng)
    return patches


def ring_views(options: SceneOptions, rng) -> list[View]:
    """Cameras on a horizontal ring camera_height above the ground, each looking at a point
    near the building's axis, aim_height above the ground."""
    K = intrinsics(*options.image_size, math.radians(options.horizontal_fov_deg))
    ground_y = options.ground_y
    views = []
    for index in range(options.num_views):
        jitter = rng.uniform(-1, 1) * options.angle_jitter_deg
        angle = math.radians(360.0 * index / options.num_views + jitter)
        center = options.ring_radius * np.array([math.sin(angle), 0.0, math.cos(angle)])
        center[1] = ground_y - options.camera_height
        aim = np.array([0.0, ground_y - options.aim_height, 0.0])
        target = aim + rng.uniform(-1, 1, size=3) * options.aim_jitter * np.array([1.0, 0.5, 1.0])
        views.append(View(K, *look_at(center, target)))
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


def scene_layout(
    textures: list[np.ndarray], options: SceneOptions, rng
) -> tuple[list[Patch], list[View]]:
    """The building, the ground, the boxes and the ring of cameras."""
    patches = building(textures, options, rng)
    patches += ground(textures, options, rng)
    patches += clutter(textures, options, rng)
    return patches, ring_views(options, rng)


def render_ring(rng, textures: list[np.ndarray], render: RenderOptions):
    """(views, photos [uint8], renderings) of one scene with ``render.doppelganger_views``
    cameras, for training pairs (``RenderOptions.doppelganger_fraction``)."""
    options = SceneOptions(num_views=render.doppelganger_views, image_size=render.image_size)
    patches, views = scene_layout(textures, options, rng)
    shots = [photograph(rng, patches, view, render, rng.normal(size=3)) for view in views]
    return views, [photo for photo, _ in shots], [rendering for _, rendering in shots]


def facade(textures: list[np.ndarray], options: StreetOptions, rng) -> list[Patch]:
    """The bays along x (y points down, the ground at y = 0, the facade in the plane z = 0,
    seen from +z): the upper part of every bay one picture, the lower part its own crop."""
    width, height = options.bay_size
    windows = textures[rng.integers(len(textures))]
    shop = height * options.shop_share
    # Seen from +z, image right is world -x: each bay's texture runs from its right corner.
    left = np.array([-width, 0.0, 0.0])
    patches = []
    for bay in range(options.num_bays):
        corner = np.array([(bay + 1) * width, -height, 0.0])
        patches.append(Patch(corner, left, np.array([0.0, height - shop, 0.0]), windows))
        if shop:
            patches.append(
                Patch(
                    corner + np.array([0.0, height - shop, 0.0]),
                    left,
                    np.array([0.0, shop, 0.0]),
                    _crop(textures, rng),
                )
            )
    return patches


def street_ground(textures: list[np.ndarray], options: StreetOptions, rng) -> list[Patch]:
    """Tiles from the facade to behind the cameras, past both ends of the street, each its own
    crop."""
    side = options.bay_size[0]
    start = -options.street_distance
    length = options.num_bays * side + 2 * options.street_distance
    depth = options.street_distance + 3 * options.position_jitter + side
    patches = []
    for col in range(math.ceil(length / side)):
        for row in range(math.ceil(depth / side)):
            corner = np.array([start + col * side, 0.0, row * side])
            patches.append(
                Patch(
                    corner, np.array([side, 0, 0.0]), np.array([0, 0, side]), _crop(textures, rng)
                )
            )
    return patches


def street_clutter(textures: list[np.ndarray], options: StreetOptions, rng) -> list[Patch]:
    """Boxes on the ground between the facade and the cameras, each face its own crop."""
    length = options.num_bays * options.bay_size[0]
    patches = []
    for _ in range(options.num_clutter_boxes):
        half = rng.uniform(0.4, 1.0, size=3)
        centre = np.array(
            [rng.uniform(0, length), -half[1], rng.uniform(1.0, options.street_distance / 2)]
        )
        patches += _turned_box(textures, centre, half, rng)
    return patches


def street_views(options: StreetOptions, rng) -> list[View]:
    """Cameras walking along the street, each facing the facade, turned by up to
    yaw_jitter_deg, looking at aim_height on it."""
    K = intrinsics(*options.image_size, math.radians(options.horizontal_fov_deg))
    bay = options.bay_size[0]
    jitter = options.position_jitter
    views = []
    for index in range(options.num_views):
        along = bay / 2 + (options.num_bays - 1) * bay * index / (options.num_views - 1)
        center = np.array(
            [
                along + rng.uniform(-jitter, jitter),
                -options.camera_height + rng.uniform(-jitter, jitter) / 2,
                options.street_distance + 3 * rng.uniform(-jitter, jitter),
            ]
        )
        yaw = math.radians(rng.uniform(-1, 1) * options.yaw_jitter_deg)
        target = center + options.street_distance * np.array([-math.sin(yaw), 0, -math.cos(yaw)])
        target[1] = -options.aim_height
        views.append(View(K, *look_at(center, target)))
    return views


def street_layout(
    textures: list[np.ndarray], options: StreetOptions, rng
) -> tuple[list[Patch], list[View]]:
    """The facade, the ground, the boxes and the cameras along the street."""
    patches = facade(textures, options, rng)
    patches += street_ground(textures, options, rng)
    patches += street_clutter(textures, options, rng)
    return patches, street_views(options, rng)


_LAYOUTS = {SceneOptions: scene_layout, StreetOptions: street_layout}


def write_scene(folder: str | Path, options: SceneOptions | StreetOptions | None = None) -> Scene:
    """Render the scene (a ring by default) into ``folder`` (images, gt.json, pairs.json) and
    return it."""
    options = options or SceneOptions()
    folder = Path(folder)
    rng = np.random.default_rng(options.seed)
    render = replace(options.render, image_size=options.image_size)
    patches, views = _LAYOUTS[type(options)](load_textures(render), options, rng)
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

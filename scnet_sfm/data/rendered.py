"""Rendered scenes with real SIFT matching: training pairs whose outliers come from image content.

A scene is a set of textured planar patches in front of the first camera: a backdrop, an
optional ground, boxes and floating panels that occlude what lies behind them. Textures are real
photos (the folders given in :class:`RenderOptions`, and the photos that ship inside
scikit-image), some tiled into repeated patterns like facades. Each view is rendered by warping
every patch's texture with its homography (OpenCV) into a z-buffer, then changed the way photos
of one place differ: exposure and gamma, shading under another light, blur and sensor noise.
Views move around the scene on purpose in the hard ways: wide orbits, forward motion, sideways
baselines and rotations about the optical axis.

pycolmap then extracts SIFT with the options ``scnet-sfm run`` uses (:class:`ExtractionOptions`)
and matches every pair of views with the tool's matcher (:class:`MatchingOptions`), a random
share of pairs with mutual nearest neighbours (no ratio test), the rest with COLMAP's ratio
test. So the outliers are the ones SIFT makes: repeated texture, near-epipolar look-alikes,
occlusion boundaries, blur.

Labels (``distances`` of the pairs layout):

- the squared symmetric epipolar distance under the true pose, in true normalized coordinates,
  as the paper labels YFCC and SUN3D (inlier if < 1e-4). In pixels: the distance to each
  epipolar line is then below about sqrt(1e-4 / 2) * f = 0.0071 f, so 3.5 px for f = 500 (a
  640 px wide image at 65 degrees) and 9.8 px for Strecha's f = 1380 at 1536 px;
- and the exact correspondence: the renderer knows the surface under every pixel, so the first
  keypoint's surface point is transferred into the second view. A match whose transfer is
  hidden there, or lands more than ``max_transfer_px`` from the second keypoint, is wrong
  however close to its epipolar line it lies; its distance is set to
  :data:`WRONG_MATCH_DISTANCE`. Keypoints off every surface keep the epipolar label.

Network inputs are normalized with :func:`scnet_sfm.two_view.normalize_keypoints`, as verify
does; a share of pairs uses COLMAP's focal guess (1.2 * the longer image side) instead of the
true focal length, as verify must for images without EXIF, and their ``E`` is then the
matrix the 8-point algorithm sees in those coordinates.

Everything is deterministic given (seed, scene index): pycolmap's CPU SIFT is, and scenes are
drawn with ``np.random.default_rng([seed, index])`` whatever the number of worker processes.
"""

from __future__ import annotations

import json
import math
import multiprocessing
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from itertools import combinations
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from ..config import apply_overrides, from_mapping, load_yaml
from ..data.dataset import PairDataset, PairRecord, concatenate_pairs, read_file_attrs, write_pairs
from ..epipolar import (
    COLMAP_FOCAL_GUESS,
    essential_from_pose,
    essential_in_intrinsics,
    relative_pose,
    rotation_from_axis_angle,
    symmetric_epipolar_distance,
)
from ..errors import ConfigError
from ..extract import ExtractionOptions
from ..match import MatchingOptions
from ..two_view import normalize_keypoints

# Distance of a match the exact correspondence proves wrong: far above the 1e-4 threshold and
# equal to the padding distance, so it weighs like any clear outlier.
WRONG_MATCH_DISTANCE = 1.0
# Image suffixes read as textures.
TEXTURE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
# Scene depth unit: the first camera looks at the scene centre at this depth (any scale works;
# only the near plane is absolute).
SCENE_DEPTH = 10.0
NEAR_PLANE = 0.05
# A transferred point is on the same surface when its inverse depth agrees this well.
DEPTH_AGREEMENT = 0.02
# Smallest texture side after downsampling to the patch's projected size.
MIN_TEXTURE_SIDE = 8


@dataclass(frozen=True)
class RenderOptions:
    """Scene, camera, photometric and matching ranges of rendered pairs (per scene, uniform).

    Attributes:
        texture_dirs: folders of photos used as textures (searched recursively).
        package_textures: also use the photos that ship inside scikit-image.
        texture_max_side: textures are downscaled to at most this many pixels per side.
        image_size: (width, height) of every rendered view.
        views_per_scene: views per scene; every pair of them is matched.
        horizontal_fov_deg: range of the horizontal field of view.
        zoom_change_probability: a view other than the first draws its own field of view.
        num_boxes: (min, max) boxes in a scene.
        num_panels: (min, max) floating panels (occluders, signs, posters).
        ground_probability: a scene has a textured ground plane.
        repeated_texture_probability: a patch's texture is a small crop tiled many times.
        repeat_tiles: (min, max) tiles along a patch side for repeated textures.
        motion_weights: relative frequency of orbit, forward and lateral second views.
        max_orbit_deg: largest orbit angle about the scene centre (wide baselines).
        max_roll_deg: largest rotation about the optical axis of most views.
        large_roll_probability: a view is rolled by up to 180 degrees instead.
        exposure: (min, max) gain of a view's intensities.
        gamma: (min, max) gamma of a view.
        blur_sigma_px: (min, max) Gaussian blur of a view.
        noise_std: (min, max) Gaussian noise of a view, in grey levels.
        max_num_features: SIFT features kept per view.
        mutual_nn_fraction: share of pairs matched with mutual nearest neighbours.
        unknown_focal_fraction: share of pairs normalized with COLMAP's focal guess.
        max_transfer_px: a match is wrong when the exact correspondence is farther than this.
        min_matches: pairs with fewer matches are dropped.
        doppelganger_fraction: share of scenes that are a repeated-structure ring instead
            (:mod:`scnet_sfm.data.doppelganger`: a building whose front and back carry one
            photo, cameras around it), so that the network sees doppelganger pairs, whose
            matches are consistent and wrong; every pair of its views is matched.
        doppelganger_views: cameras on such a ring (view i and i + n/2 face opposite walls).
    """

    texture_dirs: tuple[str, ...] = ()
    package_textures: bool = True
    texture_max_side: int = 1024
    image_size: tuple[int, int] = (640, 480)
    views_per_scene: int = 3
    horizontal_fov_deg: tuple[float, float] = (40.0, 80.0)
    zoom_change_probability: float = 0.3
    num_boxes: tuple[int, int] = (0, 4)
    num_panels: tuple[int, int] = (0, 3)
    ground_probability: float = 0.6
    repeated_texture_probability: float = 0.3
    repeat_tiles: tuple[int, int] = (3, 10)
    motion_weights: tuple[float, float, float] = (0.5, 0.2, 0.3)
    max_orbit_deg: float = 45.0
    max_roll_deg: float = 20.0
    large_roll_probability: float = 0.1
    exposure: tuple[float, float] = (0.6, 1.4)
    gamma: tuple[float, float] = (0.7, 1.4)
    blur_sigma_px: tuple[float, float] = (0.0, 1.5)
    noise_std: tuple[float, float] = (0.0, 6.0)
    max_num_features: int = 4096
    mutual_nn_fraction: float = 0.5
    unknown_focal_fraction: float = 0.25
    max_transfer_px: float = 4.0
    min_matches: int = 16
    doppelganger_fraction: float = 0.0
    doppelganger_views: int = 8

    @classmethod
    def from_config(
        cls, path: str | Path | None, texture_dirs=(), overrides: list[str] | None = None
    ) -> RenderOptions:
        """Options from a YAML file (None: the defaults) with ``key=value`` overrides, and
        ``texture_dirs`` added to the file's; unknown keys are rejected."""
        values = apply_overrides(load_yaml(path) if path else {}, list(overrides or []))
        values["texture_dirs"] = [*values.get("texture_dirs", []), *map(str, texture_dirs)]
        return from_mapping(cls, values)

    def __post_init__(self) -> None:
        object.__setattr__(self, "texture_dirs", tuple(str(d) for d in self.texture_dirs))
        if self.views_per_scene < 2:
            raise ConfigError("views_per_scene must be at least 2")
        if min(self.image_size) < 64:
            raise ConfigError(f"image_size must be at least 64 x 64, got {self.image_size}")
        if self.doppelganger_views < 4:
            raise ConfigError(
                f"doppelganger_views must be at least 4, got {self.doppelganger_views}"
            )
        for name in (
            "mutual_nn_fraction",
            "unknown_focal_fraction",
            "ground_probability",
            "doppelganger_fraction",
        ):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if sum(self.motion_weights) <= 0 or min(self.motion_weights) < 0:
            raise ConfigError(f"motion_weights must be >= 0 and not all 0: {self.motion_weights}")


# --------------------------------------------------------------------------- textures


def package_texture_paths() -> list[Path]:
    """The photos inside scikit-image's package data (no download)."""
    try:
        import skimage.data
    except ImportError as error:
        raise ConfigError("package_textures needs scikit-image (pip install scikit-image)") from (
            error
        )
    folder = Path(skimage.data.__file__).parent
    # Its PNG and JPEG photos; the TIFFs are multi-page stacks OpenCV cannot read.
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg"))


def texture_paths(options: RenderOptions) -> list[Path]:
    """Every texture file of the options, sorted (the order seeds depend on)."""
    paths = package_texture_paths() if options.package_textures else []
    for folder in options.texture_dirs:
        folder = Path(folder).expanduser()
        if not folder.is_dir():
            raise ConfigError(f"texture folder not found: {folder}")
        paths += sorted(p for p in folder.rglob("*") if p.suffix.lower() in TEXTURE_SUFFIXES)
    if not paths:
        raise ConfigError("no textures: give texture_dirs or enable package_textures")
    return paths


def load_textures(options: RenderOptions) -> list[np.ndarray]:
    """Grey textures (uint8), downscaled to texture_max_side; flat images are left out."""
    textures = []
    for path in texture_paths(options):
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise ConfigError(f"cannot read texture {path}")
        scale = options.texture_max_side / max(image.shape)
        if scale < 1:
            image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        if image.std() > 8 and min(image.shape) >= 32:  # masks and flat images give no features
            textures.append(image)
    if not textures:
        raise ConfigError("no usable texture (all are flat or tiny)")
    return textures


def _patch_texture(rng, textures: list[np.ndarray], options: RenderOptions) -> np.ndarray:
    texture = textures[rng.integers(len(textures))]
    if rng.random() >= options.repeated_texture_probability:
        return texture
    # A repeated pattern: one crop tiled, the way windows repeat along a facade.
    height, width = texture.shape
    side = int(rng.uniform(0.1, 0.35) * min(height, width))
    row, col = rng.integers(height - side + 1), rng.integers(width - side + 1)
    crop = texture[row : row + side, col : col + side]
    tiles = rng.integers(options.repeat_tiles[0], options.repeat_tiles[1] + 1, size=2)
    tiled = np.tile(crop, (tiles[1], tiles[0]))
    scale = options.texture_max_side / max(tiled.shape)
    if scale < 1:
        tiled = cv2.resize(tiled, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return tiled


# --------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class Patch:
    """A textured parallelogram: world point origin + s * u + r * v for s, r in [0, 1], texture
    pixel (s * width, r * height)."""

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    texture: np.ndarray

    def texture_to_world(self) -> np.ndarray:
        """[3, 3] A with X = A @ (a, b, 1) for texture pixel (a, b)."""
        height, width = self.texture.shape
        return np.stack([self.u / width, self.v / height, self.origin], axis=1)

    @property
    def normal(self) -> np.ndarray:
        normal = np.cross(self.u, self.v)
        return normal / np.linalg.norm(normal)


@dataclass(frozen=True)
class View:
    """A pinhole camera: K (COLMAP convention: top-left pixel centre at 0.5, 0.5) and
    world-to-camera R, t (x_cam = R x_world + t)."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray


def _rect(center, u, v, texture) -> Patch:
    return Patch(center - u / 2 - v / 2, u, v, texture)


def _tilted_axes(rng, max_tilt_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit in-plane axes of a plane facing the first camera, tilted by up to max_tilt_deg."""
    tilt = np.deg2rad(max_tilt_deg) * rng.uniform(-1, 1, size=3) * np.array([1, 1, 0.3])
    rotation = rotation_from_axis_angle(tilt)
    return rotation[:, 0], rotation[:, 1]


def random_scene(rng, textures: list[np.ndarray], options: RenderOptions, fov: float):
    """Patches of one scene, in the first camera's frame (it looks down +z, y points down)."""
    depth = SCENE_DEPTH
    half_view = math.tan(fov / 2)
    patches = []
    back = depth * rng.uniform(1.2, 2.0)
    u, v = _tilted_axes(rng, 30.0)
    size = 2 * back * half_view * 1.8  # covers the first view and most of the others
    patches.append(
        _rect(np.array([0, 0, back]), u * size, v * size, _patch_texture(rng, textures, options))
    )
    if rng.random() < options.ground_probability:
        height = depth * rng.uniform(0.15, 0.5)
        near, far = 0.2 * depth, back * 1.2
        patches.append(
            Patch(
                np.array([-3 * depth, height, far]),
                np.array([6 * depth, 0, 0]),
                np.array([0, 0, near - far]),
                _patch_texture(rng, textures, options),
            )
        )
    for _ in range(rng.integers(options.num_boxes[0], options.num_boxes[1] + 1)):
        patches += _box(rng, textures, options, depth, half_view)
    for _ in range(rng.integers(options.num_panels[0], options.num_panels[1] + 1)):
        z = depth * rng.uniform(0.3, 1.0)
        center = np.array([*(rng.uniform(-0.8, 0.8, size=2) * z * half_view), z])
        u, v = _tilted_axes(rng, 50.0)
        extent = depth * rng.uniform(0.1, 0.5, size=2)
        patches.append(
            _rect(center, u * extent[0], v * extent[1], _patch_texture(rng, textures, options))
        )
    return patches


def _box(rng, textures, options: RenderOptions, depth: float, half_view: float) -> list[Patch]:
    z = depth * rng.uniform(0.5, 1.1)
    center = np.array([*(rng.uniform(-0.7, 0.7, size=2) * z * half_view), z])
    rotation = rotation_from_axis_angle(np.array([0, rng.uniform(-np.pi, np.pi), 0]))
    half = depth * rng.uniform(0.05, 0.2, size=3)
    return box_faces(center, rotation, half, lambda: _patch_texture(rng, textures, options))


def box_faces(
    center: np.ndarray,
    rotation: np.ndarray,
    half: np.ndarray,
    texture: Callable[[], np.ndarray],
) -> list[Patch]:
    """The six faces of a box (half extents ``half`` along the columns of ``rotation``), each
    with a texture from ``texture()``, called face by face."""
    faces = []
    for axis in range(3):
        first, second = (axis + 1) % 3, (axis + 2) % 3
        for sign in (-1, 1):
            offset = rotation[:, axis] * half[axis] * sign
            u = rotation[:, first] * 2 * half[first]
            v = rotation[:, second] * 2 * half[second]
            faces.append(_rect(center + offset, u, v, texture()))
    return faces


def _pinhole(focal: float, width: int, height: int) -> np.ndarray:
    """K with the principal point at the image centre, as COLMAP initializes cameras."""
    return np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])


def intrinsics(width: int, height: int, fov: float) -> np.ndarray:
    """K of a pinhole camera whose horizontal field of view is ``fov`` radians."""
    return _pinhole(width / 2 / math.tan(fov / 2), width, height)


def look_at(
    center: np.ndarray, target: np.ndarray, roll: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) of a camera at ``center`` looking at ``target``, level (image y
    along world +y, down) and then turned by ``roll`` radians about its axis."""
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)  # image y points down, like the first camera's
    x /= np.linalg.norm(x)
    rotation = np.stack([x, np.cross(z, x), z])
    rotation = rotation_from_axis_angle(np.array([0, 0, roll])) @ rotation
    return rotation, -rotation @ center


def random_view(rng, options: RenderOptions, fov: float) -> View:
    """A camera that sees the scene centre from an orbit, a step forward or a step sideways."""
    depth = SCENE_DEPTH
    target = np.array([0, 0, depth]) + rng.normal(scale=0.1 * depth, size=3)
    weights = np.asarray(options.motion_weights, dtype=float)
    motion = rng.choice(3, p=weights / weights.sum())
    if motion == 0:  # orbit about the scene centre: wide baselines
        angles = np.deg2rad(options.max_orbit_deg) * rng.uniform(-1, 1, size=2) * [1, 0.4]
        arm = rotation_from_axis_angle(np.array([angles[1], angles[0], 0])) @ [0, 0, -depth]
        center = np.array([0, 0, depth]) + arm * rng.uniform(0.7, 1.3)
    elif motion == 1:  # forward, towards the scene
        center = np.array([*rng.normal(scale=0.1 * depth, size=2), rng.uniform(0.15, 0.5) * depth])
    else:  # a step sideways
        center = depth * np.array(
            [rng.uniform(-0.5, 0.5), rng.uniform(-0.2, 0.2), rng.uniform(-0.1, 0.1)]
        )
    large = rng.random() < options.large_roll_probability
    roll = np.deg2rad(180.0 if large else options.max_roll_deg) * rng.uniform(-1, 1)
    rotation, translation = look_at(center, target, roll)
    width, height = options.image_size
    return View(intrinsics(width, height, fov), rotation, translation)


# --------------------------------------------------------------------------- rendering


@dataclass(frozen=True)
class Rendering:
    """One rendered view: image [H, W] uint8, surface [H, W] int32 (patch index, -1 for none)
    and inverse depth [H, W] float32 of the visible surface."""

    image: np.ndarray
    surface: np.ndarray
    inverse_depth: np.ndarray


def _clip_near(corners_tex: np.ndarray, depths: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: the part of a texture-space polygon whose camera depth > NEAR."""
    kept = []
    count = len(corners_tex)
    for i in range(count):
        a, b = corners_tex[i], corners_tex[(i + 1) % count]
        da, db = depths[i] - NEAR_PLANE, depths[(i + 1) % count] - NEAR_PLANE
        if da > 0:
            kept.append(a)
        if (da > 0) != (db > 0):
            kept.append(a + (b - a) * da / (da - db))
    return np.asarray(kept)


def _pixel_rays(view: View, width: int, height: int) -> np.ndarray:
    """[H, W, 3] K^-1 (x, y, 1) at the pixel centres (COLMAP: x = column + 0.5)."""
    cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pixels = np.stack([cols, rows, np.ones_like(cols)], axis=-1)
    return pixels @ np.linalg.inv(view.K).T


def render_view(patches: list[Patch], view: View, options: RenderOptions) -> Rendering:
    """Z-buffered rendering of the patches' textures (no photometric change)."""
    width, height = options.image_size
    image = np.zeros((height, width), np.float32)
    surface = np.full((height, width), -1, np.int32)
    inverse_depth = np.zeros((height, width), np.float32)
    rays = _pixel_rays(view, width, height)
    # OpenCV puts pixel centres at integers, COLMAP at +0.5: render with the shifted K.
    to_opencv = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]])
    for index, patch in enumerate(patches):
        drawn = _draw_patch(patch, view, to_opencv @ view.K, (width, height))
        if drawn is None:
            continue
        color, mask = drawn
        normal = view.R @ patch.normal
        offset = normal @ (view.R @ patch.origin + view.t)
        rows, cols = np.nonzero(mask)
        patch_inverse_depth = (rays[rows, cols] @ normal / offset).astype(np.float32)
        closer = patch_inverse_depth > inverse_depth[rows, cols]
        rows, cols = rows[closer], cols[closer]
        image[rows, cols] = color[rows, cols]
        surface[rows, cols] = index
        inverse_depth[rows, cols] = patch_inverse_depth[closer]
    return Rendering(image, surface, inverse_depth)


def _draw_patch(patch: Patch, view: View, K: np.ndarray, size: tuple[int, int]):
    """(warped texture [H, W] float32, mask [H, W] bool) of a patch, or None if unseen."""
    texture = patch.texture.astype(np.float32)
    height, width = texture.shape
    to_camera = view.R @ patch.texture_to_world() + np.outer(view.t, [0, 0, 1])
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], dtype=float)
    depths = (np.c_[corners, np.ones(4)] @ to_camera.T)[:, 2]
    polygon = _clip_near(corners, depths)
    if len(polygon) < 3:
        return None
    homography = K @ to_camera
    projected = np.c_[polygon, np.ones(len(polygon))] @ homography.T
    projected = projected[:, :2] / projected[:, 2:]
    area = cv2.contourArea(projected.astype(np.float32))
    if area < 1 or not _overlaps(projected, size):
        return None
    # Texture pixels the patch covers per image pixel: downsample first, or the warp aliases
    # into features no camera would see.
    scale = math.sqrt(area / max(cv2.contourArea(polygon.astype(np.float32)), 1e-9))
    if scale < 0.8:
        new_size = (
            max(MIN_TEXTURE_SIDE, round(width * scale)),
            max(MIN_TEXTURE_SIDE, round(height * scale)),
        )
        texture = cv2.resize(texture, new_size, interpolation=cv2.INTER_AREA)
        homography = homography @ np.diag([width / new_size[0], height / new_size[1], 1])
    color = cv2.warpPerspective(
        texture, homography, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )
    mask = np.zeros(size[::-1], np.uint8)
    clipped = np.clip(projected, -4 * max(size), 5 * max(size))  # stays in int32 after shift
    cv2.fillPoly(mask, [np.round(clipped * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    return color, mask.astype(bool)


def _overlaps(projected: np.ndarray, size: tuple[int, int]) -> bool:
    low, high = projected.min(axis=0), projected.max(axis=0)
    return bool(high[0] > 0 and high[1] > 0 and low[0] < size[0] and low[1] < size[1])


def photometric(rng, rendering: Rendering, options: RenderOptions) -> np.ndarray:
    """The view as a camera records it: exposure, gamma, blur and noise, as uint8."""
    image = rendering.image / 255.0
    image = np.clip(image * rng.uniform(*options.exposure), 0, 1) ** rng.uniform(*options.gamma)
    sigma = rng.uniform(*options.blur_sigma_px)
    if sigma > 0.3:
        image = cv2.GaussianBlur(image, (0, 0), sigma)
    image = image * 255 + rng.normal(scale=rng.uniform(*options.noise_std), size=image.shape)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def shade(patches: list[Patch], rendering: Rendering, light: np.ndarray) -> Rendering:
    """Lambertian shading of each patch under the view's light (lighting changes by view)."""
    # The last factor is for surface -1 (no patch), which stays black.
    factors = np.array([0.35 + 0.65 * abs(p.normal @ light) for p in patches] + [1.0])
    image = rendering.image * factors[rendering.surface].astype(np.float32)
    return Rendering(image, rendering.surface, rendering.inverse_depth)


# --------------------------------------------------------------------------- matching and labels


@dataclass(frozen=True)
class Features:
    keypoints: pycolmap.FeatureKeypoints
    descriptors: pycolmap.FeatureDescriptors
    xy: np.ndarray  # [M, 2] float64 pixel positions, COLMAP convention


class SiftPipeline:
    """pycolmap SIFT extraction and matching on one CPU thread, with the tool's options."""

    def __init__(self, options: RenderOptions):
        extraction = ExtractionOptions(max_num_features=options.max_num_features, num_threads=1)
        self.extractor = pycolmap.FeatureExtractor.create(
            extraction.extraction_options(), pycolmap.Device.cpu
        )
        self.matchers = {
            mutual_nn: pycolmap.FeatureMatcher.create(
                MatchingOptions(mutual_nn=mutual_nn, num_threads=1).matching_options(),
                pycolmap.Device.cpu,
            )
            for mutual_nn in (False, True)
        }

    def extract(self, image: np.ndarray) -> Features:
        keypoints, descriptors = self.extractor.extract_from_uint8_array(image)
        xy = np.array([(k.x, k.y) for k in keypoints], dtype=np.float64).reshape(-1, 2)
        return Features(keypoints, descriptors, xy)

    def match(self, first: Features, second: Features, mutual_nn: bool) -> np.ndarray:
        """[K, 2] keypoint indices of the matches."""
        if len(first.xy) == 0 or len(second.xy) == 0:
            return np.zeros((0, 2), np.int64)
        matcher = self.matchers[mutual_nn]
        matches = matcher.match(
            first.keypoints, first.descriptors, second.keypoints, second.descriptors
        )
        return np.asarray(matches, dtype=np.int64).reshape(-1, 2)


def transfer_errors(
    x1: np.ndarray, view1: View, rendering1: Rendering, view2: View, rendering2: Rendering, x2
) -> np.ndarray:
    """Pixel distance from each x2 to the exact correspondence of x1 in view 2; inf where that
    point is hidden or outside view 2, NaN where x1 lies on no surface."""
    height, width = rendering1.surface.shape
    cols = np.clip(x1[:, 0].astype(int), 0, width - 1)
    rows = np.clip(x1[:, 1].astype(int), 0, height - 1)
    surface = rendering1.surface[rows, cols]
    inverse_depth = rendering1.inverse_depth[rows, cols].astype(np.float64)
    errors = np.full(len(x1), np.nan)
    on_surface = (surface >= 0) & (inverse_depth > 0)
    rays = np.c_[x1, np.ones(len(x1))] @ np.linalg.inv(view1.K).T
    camera1 = rays / np.where(on_surface, inverse_depth, 1.0)[:, None]
    world = (camera1 - view1.t) @ view1.R  # R^T (x - t)
    camera2 = world @ view2.R.T + view2.t
    depth2 = camera2[:, 2]
    pixels = camera2 @ view2.K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = pixels[:, :2] / pixels[:, 2:]
    inside = (depth2 > NEAR_PLANE) & np.all(np.isfinite(projected), axis=1)
    inside &= (projected[:, 0] >= 0) & (projected[:, 0] < width)
    inside &= (projected[:, 1] >= 0) & (projected[:, 1] < height)
    cols2 = np.clip(np.nan_to_num(projected[:, 0]).astype(int), 0, width - 1)
    rows2 = np.clip(np.nan_to_num(projected[:, 1]).astype(int), 0, height - 1)
    seen = inside & (rendering2.surface[rows2, cols2] == surface)
    with np.errstate(divide="ignore", invalid="ignore"):
        agreement = np.abs(rendering2.inverse_depth[rows2, cols2] * depth2 - 1)
    seen &= agreement < DEPTH_AGREEMENT
    errors[on_surface] = np.inf
    visible = on_surface & seen
    errors[visible] = np.linalg.norm(projected[visible] - x2[visible], axis=1)
    return errors


def _camera(K: np.ndarray, width: int, height: int) -> pycolmap.Camera:
    return pycolmap.Camera(
        model="PINHOLE", width=width, height=height, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    )


def _guessed_intrinsics(width: int, height: int) -> np.ndarray:
    return _pinhole(COLMAP_FOCAL_GUESS * max(width, height), width, height)


def label_matches(x1, x2, view1: View, view2: View, renderings, options: RenderOptions):
    """(distances [K] float32, E [3, 3], R, unit t) of matched pixels x1 -> x2 (module doc)."""
    rotation, translation = relative_pose(view1.R, view1.t, view2.R, view2.t)
    translation = translation / np.linalg.norm(translation)
    essential = essential_from_pose(rotation, translation)
    width, height = options.image_size
    true1 = normalize_keypoints(_camera(view1.K, width, height), x1)
    true2 = normalize_keypoints(_camera(view2.K, width, height), x2)
    distances = symmetric_epipolar_distance(essential, true1, true2)
    errors = transfer_errors(x1, view1, renderings[0], view2, renderings[1], x2)
    wrong = ~np.isnan(errors) & ~(errors <= options.max_transfer_px)
    distances[wrong] = WRONG_MATCH_DISTANCE
    return distances.astype(np.float32), essential, rotation, translation


def pair_record(rng, views, renderings, features, pipeline: SiftPipeline, name: str, options):
    """The labelled record of two views (each a pair: views, renderings, features), or None
    if they have too few matches."""
    mutual_nn = bool(rng.random() < options.mutual_nn_fraction)
    known_focal = bool(rng.random() >= options.unknown_focal_fraction)
    matches = pipeline.match(features[0], features[1], mutual_nn)
    if len(matches) < options.min_matches:
        return None
    x1 = features[0].xy[matches[:, 0]]
    x2 = features[1].xy[matches[:, 1]]
    distances, essential, rotation, translation = label_matches(
        x1, x2, views[0], views[1], renderings, options
    )
    width, height = options.image_size
    if known_focal:
        inputs = (views[0].K, views[1].K)
    else:
        inputs = (_guessed_intrinsics(width, height),) * 2
        essential = essential_in_intrinsics(essential, views[0].K, views[1].K, *inputs)
    corr = np.c_[
        normalize_keypoints(_camera(inputs[0], width, height), x1),
        normalize_keypoints(_camera(inputs[1], width, height), x2),
    ]
    return PairRecord(
        corr.astype(np.float32),
        distances,
        essential,
        rotation,
        translation,
        source="rendered",
        name=name,
        attrs={"mutual_nn": mutual_nn, "known_focal": known_focal},
    )


# --------------------------------------------------------------------------- scenes to records


def render_scene(rng, textures: list[np.ndarray], options: RenderOptions):
    """(views, photos [uint8], renderings) of one random scene."""
    fov = np.deg2rad(rng.uniform(*options.horizontal_fov_deg))
    patches = random_scene(rng, textures, options, fov)
    width, height = options.image_size
    views = [View(intrinsics(width, height, fov), np.eye(3), np.zeros(3))]
    for _ in range(options.views_per_scene - 1):
        zoom = rng.random() < options.zoom_change_probability
        view_fov = np.deg2rad(rng.uniform(*options.horizontal_fov_deg)) if zoom else fov
        views.append(random_view(rng, options, view_fov))
    base_light = rng.normal(size=3)
    photos, renderings = [], []
    for view in views:
        light = base_light + rng.normal(scale=0.5, size=3)
        photo, rendering = photograph(rng, patches, view, options, light)
        photos.append(photo)
        renderings.append(rendering)
    return views, photos, renderings


def photograph(rng, patches: list[Patch], view: View, options: RenderOptions, light: np.ndarray):
    """(photo [uint8], rendering) of one view under a directional light, as a camera records
    it (:func:`photometric`)."""
    rendering = shade(patches, render_view(patches, view, options), light / np.linalg.norm(light))
    return photometric(rng, rendering, options), rendering


def scene_records(
    index: int, seed: int, textures, options: RenderOptions, pipeline: SiftPipeline
) -> list[PairRecord]:
    """Every labelled pair of scene ``index``; depends only on (seed, index)."""
    rng = np.random.default_rng([seed, index])
    if options.doppelganger_fraction and rng.random() < options.doppelganger_fraction:
        from .doppelganger import render_ring  # it builds on this module

        views, photos, renderings = render_ring(rng, textures, options)
    else:
        views, photos, renderings = render_scene(rng, textures, options)
    features = [pipeline.extract(photo) for photo in photos]
    records = []
    for i, j in combinations(range(len(views)), 2):
        record = pair_record(
            rng,
            (views[i], views[j]),
            (renderings[i], renderings[j]),
            (features[i], features[j]),
            pipeline,
            f"scene_{index:06d}_{i}_{j}",
            options,
        )
        if record is not None:
            records.append(record)
    return records


# Worker state of render_records' process pool (set by _init_worker in each worker).
_WORKER: dict = {}


def _init_worker(options: RenderOptions) -> None:
    cv2.setNumThreads(1)
    _WORKER.update(options=options, textures=load_textures(options), pipeline=SiftPipeline(options))


def _worker_scene(task: tuple[int, int]) -> list[PairRecord]:
    index, seed = task
    return scene_records(index, seed, _WORKER["textures"], _WORKER["options"], _WORKER["pipeline"])


def render_records(
    scenes: range, options: RenderOptions, seed: int = 0, workers: int = 0
) -> Iterator[PairRecord]:
    """The pairs of the given scene indices in order; ``workers`` > 0 renders them in that many
    processes (the same records as 0)."""
    tasks = [(index, seed) for index in scenes]
    if workers <= 0:
        _init_worker(options)
        try:
            for task in tasks:
                yield from _worker_scene(task)
        finally:
            _WORKER.clear()
        return
    # Spawned, not forked: no copies of torch or pycolmap state. An executor rather than a
    # multiprocessing.Pool: a worker that dies makes it raise BrokenProcessPool, where a Pool
    # waited for the lost task forever (seen once in the test suite).
    executor = ProcessPoolExecutor(
        workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(options,),
    )
    try:
        for records in executor.map(_worker_scene, tasks, chunksize=2):
            yield from records
    finally:
        executor.shutdown(wait=True, cancel_futures=True)


def rendered_generator_description(scenes: range, options: RenderOptions, seed: int) -> str:
    """The JSON that write_rendered stores as the file's ``generator`` attr."""
    return json.dumps(
        {
            "kind": "rendered",
            "scenes": [scenes.start, scenes.stop],
            "seed": seed,
            "options": asdict(options),
        }
    )


def write_rendered(
    path: str | Path,
    scenes: range,
    options: RenderOptions | None = None,
    seed: int = 0,
    workers: int = 0,
    chunk_scenes: int = 100,
    progress: bool = False,
) -> tuple[Path, int]:
    """Render, match and label the scenes ``scenes`` (e.g. range(0, 2000)) into a pairs file;
    returns (path, number of pairs).

    The scenes are made in chunks of ``chunk_scenes``, each its own file next to ``path``
    (``<stem>.scenes-<start>-<stop>.h5``); an interrupted run starts again from the chunks it
    has, and the finished chunks are joined into ``path`` and removed. Scene i depends only on
    (seed, i), so the result is the same for any chunk size or number of workers. A ``path``
    made with the same settings is kept as it is; one made with other settings is an error.
    """
    options = options or RenderOptions()
    path = Path(path)
    if chunk_scenes < 1:
        raise ConfigError(f"chunk_scenes must be at least 1, got {chunk_scenes}")
    description = rendered_generator_description(scenes, options, seed)
    if path.exists():
        _check_generator(path, description)
        return path, len(PairDataset(path))
    chunks = []
    bar = _progress_bar(len(scenes), progress)
    for first in range(scenes.start, scenes.stop, chunk_scenes):
        chunk = range(first, min(first + chunk_scenes, scenes.stop))
        chunk_path = path.with_name(f"{path.stem}.scenes-{chunk.start}-{chunk.stop}.h5")
        chunk_description = rendered_generator_description(chunk, options, seed)
        if chunk_path.exists():
            _check_generator(chunk_path, chunk_description)
        else:
            records = render_records(chunk, options, seed, workers)
            write_pairs(chunk_path, records, attrs={"generator": chunk_description})
        chunks.append(chunk_path)
        bar.update(len(chunk))
    bar.close()
    count = concatenate_pairs(path, chunks, attrs={"generator": description})
    for chunk_path in chunks:
        chunk_path.unlink()
    return path, count


def _check_generator(path: Path, description: str) -> None:
    if read_file_attrs(path).get("generator") != description:
        raise ConfigError(f"{path} holds pairs rendered with other settings; remove it first")


def _progress_bar(total: int, enabled: bool) -> tqdm:
    return tqdm(total=total, desc="rendered scenes", unit="scene", disable=not enabled)

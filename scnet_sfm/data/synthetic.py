"""Geometric synthetic two-view correspondences: cheap, unlimited, with exact labels.

Random calibrated cameras looking at random 3D points; inliers are noisy projections. Outliers
are uniform over the second image's field of view, plus optional structured outliers that look
like the hard cases of real SIFT matching:

- near-epipolar look-alikes: a true correspondence whose second point slides along its epipolar
  line and off it by a few pixels (a similar-looking point on the same line);
- repeated texture: a planar patch (a facade) whose true matches are all shifted by one constant
  offset in the second image (the next period of the pattern);
- clustered: a blob of the first image matched to a blob elsewhere in the second image with a
  locally consistent similarity motion (a wrongly matched object).

Every correspondence is labelled by its distance under the true geometry, never by how it was
generated: a look-alike that lands within the threshold of its line is an inlier, as it would
be in real data. :func:`random_pair` draws one scene with fixed options;
:func:`random_training_pair` first draws per-pair options (field of view, N, inlier ratio,
noise, outlier mix) from :class:`SyntheticDatasetOptions`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..epipolar import (
    COLMAP_FOCAL_GUESS,
    essential_from_pose,
    essential_in_intrinsics,
    rotation_from_axis_angle,
    symmetric_epipolar_distance,
)
from ..errors import ConfigError

# Pose draws before giving up on a scene whose views barely overlap (never reached in practice:
# even a 0.3 field of view at 30 degrees of rotation keeps a few percent of points visible).
MAX_POSE_DRAWS = 200
# A pose whose views share fewer than this fraction of candidate points is drawn again.
MIN_OVERLAP = 0.02


@dataclass(frozen=True)
class SyntheticPairOptions:
    """Options of one random two-view scene.

    Attributes:
        num_correspondences: N per pair.
        inlier_ratio: (min, max) fraction of true correspondences, drawn uniformly.
        max_rotation_deg: largest relative rotation.
        depth: (min, max) scene depth in units of the baseline.
        field_of_view: half-width of the normalized image plane (tan of half the FOV).
        noise: keypoint noise std in normalized units (1 px at f = 1000 is 1e-3).
        image_size_px: largest image side in pixels; with ``field_of_view`` it sets the focal
            length ``f = image_size_px / (2 * field_of_view)`` that converts the pixel options.
        near_epipolar_fraction: share of the outliers that are near-epipolar look-alikes.
        repeated_texture_fraction: share of the outliers from a repeated texture.
        clustered_fraction: share of the outliers in a blob-to-blob cluster.
        near_epipolar_offset_px: (min, max) distance of a look-alike from its epipolar line.
        repeat_period_px: (min, max) length of the repeated texture's constant offset.
        guessed_focal: normalize with COLMAP's focal guess (1.2 * ``image_size_px``) instead of
            the true focal length, as ``verify`` must for photos without EXIF; the labels stay
            those of the true geometry and ``E`` is the matrix in the guessed coordinates.
    """

    num_correspondences: int = 1000
    inlier_ratio: tuple[float, float] = (0.1, 0.6)
    max_rotation_deg: float = 30.0
    depth: tuple[float, float] = (2.0, 12.0)
    field_of_view: float = 0.6
    noise: float = 1e-3
    image_size_px: float = 1000.0
    near_epipolar_fraction: float = 0.0
    repeated_texture_fraction: float = 0.0
    clustered_fraction: float = 0.0
    near_epipolar_offset_px: tuple[float, float] = (2.0, 20.0)
    repeat_period_px: tuple[float, float] = (15.0, 80.0)
    guessed_focal: bool = False

    def __post_init__(self) -> None:
        structured = (
            self.near_epipolar_fraction + self.repeated_texture_fraction + self.clustered_fraction
        )
        if structured > 1 + 1e-9:
            raise ConfigError(f"structured outlier fractions sum to {structured:.3f} > 1")
        if self.num_correspondences < 1:
            raise ConfigError("num_correspondences must be at least 1")

    @property
    def focal_px(self) -> float:
        return self.image_size_px / (2 * self.field_of_view)


@dataclass(frozen=True)
class SyntheticDatasetOptions:
    """Per-pair ranges from which :func:`random_training_pair` draws each scene's options.

    Defaults aim at SIFT matches between photos: field of view from 0.3 to 1.0 (cameras of
    about 33-90 degrees; COLMAP's focal guess 1.2 * max(w, h) gives 0.42), N from 200 to 2000
    (the paper's cap), inlier ratios down to 5%, drawn log-uniformly so that low ratios (YFCC
    with SIFT has a median near 15%) are as common as in real data.

    Attributes:
        num_correspondences: (min, max) N, uniform integers.
        inlier_ratio: (min, max), log-uniform.
        field_of_view: (min, max) normalized half-width, uniform.
        max_rotation_deg: largest relative rotation.
        depth: (min, max) scene depth in baselines.
        noise_px: (min, max) keypoint noise std in pixels, uniform.
        image_size_px: (min, max) largest image side, uniform.
        near_epipolar_fraction: (min, max) share of outliers that are look-alikes.
        repeated_texture_fraction: (min, max) share from a repeated texture.
        clustered_fraction: (min, max) share in a cluster; the three shares are drawn
            independently and the remaining outliers are uniform.
        near_epipolar_offset_px: look-alike distance from the line, as in SyntheticPairOptions.
        repeat_period_px: repeated texture offset, as in SyntheticPairOptions.
        unknown_focal_fraction: share of pairs normalized with COLMAP's focal guess
            (``SyntheticPairOptions.guessed_focal``).
    """

    num_correspondences: tuple[int, int] = (200, 2000)
    inlier_ratio: tuple[float, float] = (0.05, 0.6)
    field_of_view: tuple[float, float] = (0.3, 1.0)
    max_rotation_deg: float = 30.0
    depth: tuple[float, float] = (2.0, 12.0)
    noise_px: tuple[float, float] = (0.5, 2.0)
    image_size_px: tuple[float, float] = (640.0, 1600.0)
    near_epipolar_fraction: tuple[float, float] = (0.0, 0.3)
    repeated_texture_fraction: tuple[float, float] = (0.0, 0.3)
    clustered_fraction: tuple[float, float] = (0.0, 0.3)
    near_epipolar_offset_px: tuple[float, float] = (2.0, 20.0)
    repeat_period_px: tuple[float, float] = (15.0, 80.0)
    unknown_focal_fraction: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.unknown_focal_fraction <= 1:
            raise ConfigError(
                f"unknown_focal_fraction must be in [0, 1], got {self.unknown_focal_fraction}"
            )
        for name in ("num_correspondences", "inlier_ratio", "field_of_view", "noise_px"):
            low, high = getattr(self, name)
            if not 0 < low <= high:
                raise ConfigError(f"{name} must be a range 0 < min <= max, got {(low, high)}")
        if self.inlier_ratio[1] > 1:
            raise ConfigError(f"inlier_ratio must stay within (0, 1], got {self.inlier_ratio}")
        most = sum(
            getattr(self, name)[1]
            for name in (
                "near_epipolar_fraction",
                "repeated_texture_fraction",
                "clustered_fraction",
            )
        )
        if most > 1 + 1e-9:
            raise ConfigError(f"the structured outlier fractions can sum to {most:.3f} > 1")


@dataclass(frozen=True)
class SyntheticPair:
    """corr [N, 4] float32 (x1, y1, x2, y2), distances [N] squared symmetric epipolar distance
    under the true geometry, E [3, 3], R [3, 3], t [3] (x2 = R x1 + t, unit t)."""

    corr: np.ndarray
    distances: np.ndarray
    E: np.ndarray
    R: np.ndarray
    t: np.ndarray


def sample_pair_options(
    rng: np.random.Generator, ranges: SyntheticDatasetOptions
) -> SyntheticPairOptions:
    """Draw one scene's options from the dataset ranges."""
    fov = rng.uniform(*ranges.field_of_view)
    image_size = rng.uniform(*ranges.image_size_px)
    focal = image_size / (2 * fov)
    ratio = math.exp(rng.uniform(*np.log(ranges.inlier_ratio)))
    low, high = ranges.num_correspondences
    return SyntheticPairOptions(
        num_correspondences=int(rng.integers(low, high + 1)),
        inlier_ratio=(ratio, ratio),
        max_rotation_deg=ranges.max_rotation_deg,
        depth=ranges.depth,
        field_of_view=fov,
        noise=rng.uniform(*ranges.noise_px) / focal,
        image_size_px=image_size,
        near_epipolar_fraction=rng.uniform(*ranges.near_epipolar_fraction),
        repeated_texture_fraction=rng.uniform(*ranges.repeated_texture_fraction),
        clustered_fraction=rng.uniform(*ranges.clustered_fraction),
        near_epipolar_offset_px=ranges.near_epipolar_offset_px,
        repeat_period_px=ranges.repeat_period_px,
        # Drawn last, and only when asked for, so that earlier settings keep their pairs.
        guessed_focal=bool(
            ranges.unknown_focal_fraction and rng.random() < ranges.unknown_focal_fraction
        ),
    )


def random_training_pair(
    rng: np.random.Generator, ranges: SyntheticDatasetOptions
) -> tuple[SyntheticPair, SyntheticPairOptions]:
    """One scene with per-pair options drawn from ``ranges``; returns the pair and its options."""
    options = sample_pair_options(rng, ranges)
    return random_pair(rng, options), options


def random_pair(rng: np.random.Generator, options: SyntheticPairOptions) -> SyntheticPair:
    """One random two-view problem.

    Without structured outliers it draws exactly what earlier versions drew, so fixed-seed
    callers keep their pairs.
    """
    n = options.num_correspondences
    fov = options.field_of_view
    pose = _random_pose(rng, options.max_rotation_deg)
    num_inliers = round(n * rng.uniform(*options.inlier_ratio))
    num_outliers = n - num_inliers
    near = round(num_outliers * options.near_epipolar_fraction)
    repeated = round(num_outliers * options.repeated_texture_fraction)
    clustered = min(
        round(num_outliers * options.clustered_fraction), num_outliers - near - repeated
    )
    uniform = num_outliers - near - repeated - clustered

    rotation, translation, x1, x2 = _visible_scene(rng, options, num_inliers + near, pose)
    essential = essential_from_pose(rotation, translation)
    parts = [
        np.hstack(_add_noise(rng, x1[:num_inliers], x2[:num_inliers], options.noise)),
        _near_epipolar(rng, x1[num_inliers:], x2[num_inliers:], essential, options),
        _repeated_texture(rng, rotation, translation, repeated, options),
        _clustered(rng, clustered, fov),
        np.hstack([rng.uniform(-fov, fov, size=(uniform, 2)) for _ in range(2)]),
    ]
    corr = np.vstack(parts)
    corr = corr[rng.permutation(len(corr))]
    distances = symmetric_epipolar_distance(essential, corr[:, :2], corr[:, 2:])
    if options.guessed_focal:
        corr, essential = _in_guessed_coordinates(corr, essential, options)
    return SyntheticPair(
        corr.astype(np.float32), distances.astype(np.float32), essential, rotation, translation
    )


def _in_guessed_coordinates(corr: np.ndarray, essential: np.ndarray, options: SyntheticPairOptions):
    """(corr, E) normalized with COLMAP's focal guess instead of the true focal length."""
    guess = COLMAP_FOCAL_GUESS * options.image_size_px
    true, used = np.diag([options.focal_px, options.focal_px, 1.0]), np.diag([guess, guess, 1.0])
    return (
        corr * (options.focal_px / guess),
        essential_in_intrinsics(essential, true, true, used, used),
    )


def random_batch(rng: np.random.Generator, batch: int, options: SyntheticPairOptions):
    """Stacked arrays of ``batch`` pairs: corr [B, N, 4], distances [B, N], E [B, 3, 3]."""
    pairs = [random_pair(rng, options) for _ in range(batch)]
    return (
        np.stack([p.corr for p in pairs]),
        np.stack([p.distances for p in pairs]),
        np.stack([p.E for p in pairs]).astype(np.float32),
    )


# --------------------------------------------------------------------------------------------
# Scene and outlier generators
# --------------------------------------------------------------------------------------------


def _random_pose(rng: np.random.Generator, max_rotation_deg: float):
    axis = rng.normal(size=3)
    angle = np.deg2rad(rng.uniform(0, max_rotation_deg))
    rotation = rotation_from_axis_angle(axis / np.linalg.norm(axis) * angle)
    translation = rng.normal(size=3)
    return rotation, translation / np.linalg.norm(translation)


def _project(points: np.ndarray, rotation, translation, fov: float):
    """Second-view images of 3D points of the first camera frame, and which are visible."""
    points2 = points @ rotation.T + translation
    in_front = points2[:, 2] > 0.1
    image2 = points2[:, :2] / np.where(in_front, points2[:, 2], 1.0)[:, None]
    return image2, in_front & np.all(np.abs(image2) < fov, axis=1)


def _visible_scene(rng: np.random.Generator, options: SyntheticPairOptions, count: int, pose):
    """``count`` noise-free correspondences visible in both views, with the pose they used:
    ``pose`` unless its views barely overlap, then a new draw."""
    fov = options.field_of_view
    rotation, translation = pose
    for _ in range(MAX_POSE_DRAWS):
        x1, x2 = np.empty((0, 2)), np.empty((0, 2))
        while len(x1) < count:  # rejection-sample points visible in both views
            candidates = 4 * count
            image1 = rng.uniform(-fov, fov, size=(candidates, 2))
            depth = rng.uniform(*options.depth, size=(candidates, 1))
            image2, visible = _project(
                np.hstack([image1, np.ones((candidates, 1))]) * depth, rotation, translation, fov
            )
            if visible.mean() < MIN_OVERLAP:
                break
            x1 = np.vstack([x1, image1[visible]])
            x2 = np.vstack([x2, image2[visible]])
        if len(x1) >= count:
            return rotation, translation, x1[:count], x2[:count]
        rotation, translation = _random_pose(rng, options.max_rotation_deg)
    raise RuntimeError(
        f"no pose with overlapping views in {MAX_POSE_DRAWS} draws (field_of_view {fov})"
    )


def _add_noise(rng, x1, x2, noise: float):
    return x1 + rng.normal(scale=noise, size=x1.shape), x2 + rng.normal(scale=noise, size=x2.shape)


def _near_epipolar(rng, x1, x2, essential, options: SyntheticPairOptions) -> np.ndarray:
    """True matches whose second point slides along its epipolar line and a few px off it."""
    if len(x1) == 0:
        return np.empty((0, 4))
    lines = np.hstack([x1, np.ones((len(x1), 1))]) @ essential.T  # l = E x1 in image 2
    normals = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True).clip(1e-12)
    along = np.stack([-normals[:, 1], normals[:, 0]], axis=1)
    fov = options.field_of_view
    slide = rng.uniform(-fov, fov, size=(len(x1), 1))
    offset = rng.uniform(*options.near_epipolar_offset_px, size=(len(x1), 1)) / options.focal_px
    sign = rng.choice([-1.0, 1.0], size=(len(x1), 1))
    moved = np.clip(x2 + slide * along + sign * offset * normals, -fov, fov)
    return np.hstack(_add_noise(rng, x1, moved, options.noise))


def _repeated_texture(rng, rotation, translation, count: int, options: SyntheticPairOptions):
    """True matches of a planar patch, all shifted by one offset in the second image."""
    fov = options.field_of_view
    if count == 0:
        return np.empty((0, 4))
    for _ in range(MAX_POSE_DRAWS):
        centre = rng.uniform(-0.7 * fov, 0.7 * fov, size=2)
        half = rng.uniform(0.1, 0.3) * fov
        depth = rng.uniform(*options.depth)
        angle = rng.uniform(0, 2 * np.pi)
        period = rng.uniform(*options.repeat_period_px) / options.focal_px
        shift = period * np.array([np.cos(angle), np.sin(angle)])
        image1 = centre + rng.uniform(-half, half, size=(8 * count, 2))
        points = np.hstack([image1, np.ones((len(image1), 1))]) * depth  # fronto-parallel facade
        image2, visible = _project(points, rotation, translation, fov)
        image2 = image2 + shift
        visible &= np.all(np.abs(image2) < fov, axis=1)
        if visible.sum() >= count:
            x1, x2 = image1[visible][:count], image2[visible][:count]
            return np.hstack(_add_noise(rng, x1, x2, options.noise))
    # The patch fell outside the second view every time: use uniform outliers instead.
    return rng.uniform(-fov, fov, size=(count, 4))


def _clustered(rng, count: int, fov: float) -> np.ndarray:
    """A blob of the first image mapped to a blob of the second by a random similarity."""
    if count == 0:
        return np.empty((0, 4))
    centre1 = rng.uniform(-0.7 * fov, 0.7 * fov, size=2)
    centre2 = rng.uniform(-0.7 * fov, 0.7 * fov, size=2)
    spread = rng.uniform(0.05, 0.15) * fov
    offsets = rng.normal(scale=spread, size=(count, 2))
    angle = np.deg2rad(rng.uniform(-30, 30))
    scale = rng.uniform(0.7, 1.4)
    turn = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    jitter = rng.normal(scale=0.1 * spread, size=(count, 2))
    x1 = np.clip(centre1 + offsets, -fov, fov)
    x2 = np.clip(centre2 + offsets @ turn.T + jitter, -fov, fov)
    return np.hstack([x1, x2])

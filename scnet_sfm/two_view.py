"""Two-view geometry through pycolmap and OpenCV: normalization, E/F/H estimation, consistency,
the chance-consensus test.

Estimation always goes through ``pycolmap.estimate_two_view_geometry`` so that the
configuration (CALIBRATED, UNCALIBRATED, PLANAR, PANORAMIC, PLANAR_OR_PANORAMIC, WATERMARK,
DEGENERATE), the matrices and the inlier matches are decided exactly as COLMAP's own geometric
verification would decide them. In pycolmap 4.2.1 that means CALIBRATED (with E) only when both
cameras have a prior focal length; otherwise UNCALIBRATED with F (plus E and a refined shared
camera when both images share one pinhole camera, or E when one side has a prior focal), and
DEGENERATE for fisheye pairs without a prior focal length. The one estimator that is not
pycolmap's, OpenCV's USAC (:func:`usac_fundamental`), only proposes an inlier set that
pycolmap then estimates from.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap

from .epipolar import as_points, sampson_error
from .errors import GeometryError

_CONFIG = pycolmap.TwoViewGeometryConfiguration
_RANSAC_DEFAULTS = pycolmap.TwoViewGeometryOptions().ransac
# pycolmap's RANSAC always runs this many trials; a lower max_num_trials is refused.
MIN_RANSAC_TRIALS = _RANSAC_DEFAULTS.min_num_trials
# pycolmap's RANSAC stops after this multiple of the trials that draw one clean sample at its
# best model's inlier ratio with its confidence.
RANSAC_TRIALS_MULTIPLIER = _RANSAC_DEFAULTS.dyn_num_trials_multiplier
# What COLMAP's estimator returns when it found no usable model.
_FAILED_CONFIGS = (_CONFIG.UNDEFINED, _CONFIG.DEGENERATE)
# Configurations whose model is the homography H (no usable epipolar geometry).
_HOMOGRAPHY_CONFIGS = (_CONFIG.PLANAR, _CONFIG.PANORAMIC, _CONFIG.PLANAR_OR_PANORAMIC)


@dataclass(frozen=True)
class GeometryOptions:
    """Options of two-view geometry estimation (COLMAP's defaults unless noted).

    Attributes:
        min_num_inliers: fewer inliers than this make a pair DEGENERATE (COLMAP: 15).
        max_error_px: RANSAC inlier threshold in pixels (COLMAP: 4.0).
        confidence: RANSAC confidence (COLMAP: 0.999).
        max_num_trials: RANSAC iteration cap (COLMAP: 10000).
        random_seed: RANSAC seed. COLMAP's -1 seeds from the clock; a fixed seed makes a
            re-verified pair (resume, rerun) get exactly the geometry it got before.
    """

    min_num_inliers: int = 15
    max_error_px: float = 4.0
    confidence: float = 0.999
    max_num_trials: int = 10000
    random_seed: int = 0

    def __post_init__(self) -> None:
        if self.min_num_inliers < 1:
            raise GeometryError(f"min_num_inliers must be >= 1, got {self.min_num_inliers}")
        if self.max_error_px <= 0:
            raise GeometryError(f"max_error_px must be > 0, got {self.max_error_px}")
        if not 0 < self.confidence < 1:
            raise GeometryError(f"confidence must be in (0, 1), got {self.confidence}")

    def to_pycolmap(self) -> pycolmap.TwoViewGeometryOptions:
        """The equivalent pycolmap options, with the relative pose always computed."""
        options = pycolmap.TwoViewGeometryOptions()
        options.min_num_inliers = self.min_num_inliers
        # pycolmap leaves cam2_from_cam1 unset by default; mappers want it.
        options.compute_relative_pose = True
        options.ransac.max_error = self.max_error_px
        options.ransac.confidence = self.confidence
        options.ransac.max_num_trials = self.max_num_trials
        options.ransac.random_seed = self.random_seed
        return options


def has_known_focal(camera: pycolmap.Camera) -> bool:
    """Whether the camera's focal length is a prior (EXIF, calibration) rather than COLMAP's
    initial guess; only pairs of such cameras can be CALIBRATED."""
    return bool(camera.has_prior_focal_length)


def normalize_keypoints(camera: pycolmap.Camera, points: np.ndarray) -> np.ndarray:
    """Undistort pixel positions into normalized image coordinates (camera rays at z = 1).

    Uses ``camera.cam_from_img``, which inverts every COLMAP camera model including its
    distortion. Cameras without a prior focal length are normalized with the focal length
    they hold, which is COLMAP's initial guess (1.2 * max(width, height) unless set otherwise).

    Args:
        camera: the camera the points were observed with.
        points: (N, 2) pixel positions, COLMAP convention (top-left pixel centre at 0.5, 0.5).

    Returns:
        (N, 2) float64 normalized coordinates. Rows where pycolmap's undistortion fails are
        NaN; they are kept so that rows stay aligned with the input: mask them.
    """
    points = as_points(points, "points")
    return np.asarray(camera.cam_from_img(points), dtype=np.float64).reshape(-1, 2)


def estimate_geometry(
    camera1: pycolmap.Camera,
    points1: np.ndarray,
    camera2: pycolmap.Camera,
    points2: np.ndarray,
    matches: np.ndarray,
    options: GeometryOptions | None = None,
) -> pycolmap.TwoViewGeometry:
    """Estimate a pair's two-view geometry from matches exactly as COLMAP's verification does.

    Args:
        camera1: camera of the first image.
        points1: (K1, 2) keypoint pixel positions of the first image.
        camera2: camera of the second image.
        points2: (K2, 2) keypoint pixel positions of the second image.
        matches: (M, 2) keypoint indices into points1 and points2.
        options: estimation options (defaults: GeometryOptions()).

    Returns:
        The geometry, with config, E/F/H as applicable, inlier_matches ((I, 2) rows of
        ``matches``) and, unless estimation failed, cam2_from_cam1.
    """
    options = options or GeometryOptions()
    points1 = as_points(points1, "points1")
    points2 = as_points(points2, "points2")
    matches = _as_matches(matches, len(points1), len(points2))
    return pycolmap.estimate_two_view_geometry(
        camera1, points1, camera2, points2, matches, options.to_pycolmap()
    )


def estimate_geometry_from_sample(
    camera1: pycolmap.Camera,
    points1: np.ndarray,
    camera2: pycolmap.Camera,
    points2: np.ndarray,
    matches: np.ndarray,
    options: GeometryOptions,
    sample_size: int | None,
) -> pycolmap.TwoViewGeometry:
    """``estimate_geometry`` on a seeded uniform sample of at most ``sample_size`` matches
    (None: on all of them), with its inliers then counted over all ``matches`` by the model it
    found.

    For a pair already known to hold one dominant model: pycolmap's LO-RANSAC refines its
    model on every inlier each time a sample beats the best one, and on thousands of matches
    that are nearly all inliers that is most of its time (docs/performance.md), while a sample
    of a thousand or more fixes the same configuration and model. A geometry without a model
    to count with (WATERMARK: a translation of the sample's inliers) is estimated on all.
    """
    matches = _as_matches(matches, len(points1), len(points2))
    if sample_size is None or len(matches) <= sample_size:
        return estimate_geometry(camera1, points1, camera2, points2, matches, options)
    seed = options.random_seed if options.random_seed >= 0 else None
    sample = np.sort(np.random.default_rng(seed).choice(len(matches), sample_size, replace=False))
    geometry = estimate_geometry(camera1, points1, camera2, points2, matches[sample], options)
    if geometry.config in _FAILED_CONFIGS:
        return geometry
    if not is_homography(geometry) and geometry.F is None:
        return estimate_geometry(camera1, points1, camera2, points2, matches, options)
    explained = consistent_matches(geometry, points1, points2, matches, options.max_error_px)
    geometry.inlier_matches = matches[explained]
    return geometry


def geometry_from_inliers(
    camera1: pycolmap.Camera,
    points1: np.ndarray,
    camera2: pycolmap.Camera,
    points2: np.ndarray,
    inlier_matches: np.ndarray,
    options: GeometryOptions | None = None,
) -> pycolmap.TwoViewGeometry:
    """Geometry for matches a network already judged inliers (the paper's "threshold" mode).

    COLMAP's estimator runs on the network's inliers only, so config, E/F/H and the relative
    pose are decided the way COLMAP decides them; the inliers written are exactly the
    network's, as in the paper, even where a few disagree with that model. The hybrid mode
    (``estimate_geometry`` on a looser cut) is the one whose inliers agree with one model.

    Args:
        camera1, points1, camera2, points2: as in ``estimate_geometry``.
        inlier_matches: (I, 2) the matches the network accepted.
        options: estimation options (defaults: GeometryOptions()).

    Returns:
        The geometry with ``inlier_matches`` set to ``inlier_matches``; config stays what
        pycolmap decided (UNDEFINED / DEGENERATE when no model fits them).
    """
    geometry = estimate_geometry(camera1, points1, camera2, points2, inlier_matches, options)
    if geometry.config not in _FAILED_CONFIGS:
        geometry.inlier_matches = _as_matches(inlier_matches, len(points1), len(points2))
    return geometry


def usac_fundamental(
    points1: np.ndarray,
    points2: np.ndarray,
    matches: np.ndarray,
    options: GeometryOptions | None = None,
    *,
    ranked: bool,
) -> tuple[np.ndarray | None, np.ndarray]:
    """A fundamental matrix and its inliers, found by OpenCV's USAC (MSAC score, inner LO).

    pycolmap's RANSAC samples uniformly; with ``ranked`` the matches come most trusted first
    and PROSAC (Chum and Matas, CVPR 2005) samples the best-ranked ones first, which is what a
    learned score is for; without it the sampling is uniform (a cheap probe of how many
    matches one model explains). Only the inlier set and the matrix are used: the geometry
    itself is estimated by pycolmap (:func:`estimate_geometry`).

    Args:
        points1, points2: (K1, 2), (K2, 2) keypoint pixel positions.
        matches: (M, 2) keypoint indices (ranked: most trusted first).
        options: threshold, confidence, trials and seed (defaults: GeometryOptions()).
        ranked: PROSAC over ``matches`` in their order, else uniform sampling.

    Returns:
        (F, inliers): the (3, 3) matrix, None when no model was found (or OpenCV failed to
        look), and an (M,) bool mask over ``matches`` (all False without a model).
    """
    options = options or GeometryOptions()
    points1 = as_points(points1, "points1")
    points2 = as_points(points2, "points2")
    matches = _as_matches(matches, len(points1), len(points2)).astype(np.int64)
    found = np.zeros(len(matches), dtype=bool)
    if len(matches) < 8:
        return None, found
    params = cv2.UsacParams()
    params.sampler = cv2.SAMPLING_PROSAC if ranked else cv2.SAMPLING_UNIFORM
    params.score = cv2.SCORE_METHOD_MSAC
    params.loMethod = cv2.LOCAL_OPTIM_INNER_LO
    params.threshold = options.max_error_px
    params.confidence = options.confidence
    params.maxIterations = options.max_num_trials
    # OpenCV's generator is seeded per call; -1 (COLMAP's clock seed) maps to a fresh draw.
    seed = options.random_seed if options.random_seed >= 0 else np.random.randint(2**31 - 1)
    params.randomGeneratorState = seed
    try:
        matrix, mask = cv2.findFundamentalMat(
            points1[matches[:, 0]], points2[matches[:, 1]], params
        )
    except cv2.error:
        # OpenCV 5.1's USAC asserts on an empty model inside its local optimization for some
        # samples of near-degenerate sets (one seed of one rendered pair of 34 matches): it
        # found no model, which is what None says.
        return None, found
    if matrix is None or mask is None or matrix.shape != (3, 3):
        return None, found
    return matrix, mask.ravel().astype(bool)


def consistent_matches(
    geometry: pycolmap.TwoViewGeometry,
    points1: np.ndarray,
    points2: np.ndarray,
    matches: np.ndarray,
    max_error_px: float,
) -> np.ndarray:
    """Which matches a verified geometry explains within ``max_error_px`` (pixels).

    Sampson distance to F for epipolar configurations, symmetric-free forward transfer error
    of H for PLANAR / PANORAMIC ones, the residuals COLMAP's estimators threshold. A geometry
    with neither matrix (WATERMARK: COLMAP's inliers are a 2D translation of a static overlay,
    stored without a model) explains exactly its own inliers. Used by the hybrid mode to give
    back the inliers that pruning dropped once the model is known.

    Returns:
        (M,) bool mask over ``matches``.
    """
    matches = _as_matches(matches, len(points1), len(points2))
    x1 = as_points(points1, "points1")[matches[:, 0]]
    x2 = as_points(points2, "points2")[matches[:, 1]]
    if geometry.config in _HOMOGRAPHY_CONFIGS:
        projected = np.column_stack([x1, np.ones(len(x1))]) @ np.asarray(geometry.H).T
        with np.errstate(divide="ignore", invalid="ignore"):
            error = np.sum((projected[:, :2] / projected[:, 2:] - x2) ** 2, axis=1)
    elif geometry.F is not None:
        error = sampson_error(np.asarray(geometry.F), x1, x2)
    else:
        return rows_in(matches, np.asarray(geometry.inlier_matches).reshape(-1, 2))
    return np.nan_to_num(error, nan=np.inf) < max_error_px**2


def rows_in(rows: np.ndarray, table: np.ndarray) -> np.ndarray:
    """(len(rows),) bool: which (i, j) match rows of ``rows`` also appear in ``table``.

    Both are (N, 2) keypoint-index arrays (uint32 in COLMAP), packed into one int64 each.
    """

    def packed(matches: np.ndarray) -> np.ndarray:
        matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
        return matches[:, 0] << 32 | matches[:, 1]

    return np.isin(packed(rows), packed(table))


def chance_log10_probability(
    geometry: pycolmap.TwoViewGeometry,
    num_matches: int,
    camera1: pycolmap.Camera,
    camera2: pycolmap.Camera,
    max_error_px: float,
) -> float:
    """log10 of the probability that random matches alone reach the geometry's inlier count.

    The a-contrario view of verification (as in AC-RANSAC): if the ``num_matches`` matches were
    random positions in the images, each would land within ``max_error_px`` of the model with
    probability ``p``, and the inlier count would be Binomial(num_matches, p). A geometry whose
    inlier count that distribution reaches easily explains nothing. This is what lets every
    mutual-nearest-neighbour pair of unrelated images pass COLMAP's fixed 15-inlier floor:
    500 random matches in 640 x 480 images put about 15 inside any epipolar model's band, and
    RANSAC picks the model that collects the most.

    ``p``: for an epipolar model (F, E), a band around the epipolar line, which is at most the
    image diagonal ``d`` long; the Sampson error weighs both images alike, so the band's half
    width in one image is about sqrt(2) * max_error_px: ``p = 2 sqrt(2) e d / (w h)``. For a
    homography, a disc of radius ``max_error_px`` around the transferred point:
    ``p = pi e^2 / (w h)``. The larger of the two images' values is used (the conservative one).

    Returns:
        log10 P(Binomial(num_matches, p) >= number of inliers), <= 0; -inf when it underflows.
    """

    def band_probability(camera: pycolmap.Camera) -> float:
        area = float(camera.width) * float(camera.height)
        if is_homography(geometry):
            return np.pi * max_error_px**2 / area
        return 2 * np.sqrt(2) * max_error_px * np.hypot(camera.width, camera.height) / area

    probability = min(max(band_probability(camera1), band_probability(camera2)), 1.0)
    return binomial_tail_log10(len(geometry.inlier_matches), num_matches, probability)


def binomial_tail_log10(successes: int, trials: int, probability: float) -> float:
    """log10 P(Binomial(trials, probability) >= successes), summed in log space so that it
    stays finite far below float's range (-inf only when ``successes`` > ``trials``).

    Written out because importing scipy.special, which has it, cost verify's start-up far more
    than the test itself takes (docs/performance.md)."""
    if successes <= 0 or probability >= 1:
        return 0.0
    if successes > trials:
        return -np.inf
    log_factorials = np.concatenate(([0.0], np.cumsum(np.log(np.arange(1, trials + 1)))))
    counts = np.arange(successes, trials + 1)
    log_terms = (
        log_factorials[trials]
        - log_factorials[counts]
        - log_factorials[trials - counts]
        + counts * np.log(probability)
        + (trials - counts) * np.log1p(-probability)
    )
    # min: rounding can lift a tail of almost 1 a hair above it.
    return min(0.0, float(np.logaddexp.reduce(log_terms) / np.log(10)))


def explained_by_chance(
    geometry: pycolmap.TwoViewGeometry,
    num_matches: int,
    camera1: pycolmap.Camera,
    camera2: pycolmap.Camera,
    max_error_px: float,
    max_probability: float,
) -> bool:
    """Whether random matches reach the geometry's inlier count with probability at least
    ``max_probability`` (:func:`chance_log10_probability`); never for ``max_probability`` >= 1,
    which turns the test off."""
    if max_probability >= 1:
        return False
    chance = chance_log10_probability(geometry, num_matches, camera1, camera2, max_error_px)
    return chance >= np.log10(max_probability)


def is_homography(geometry: pycolmap.TwoViewGeometry) -> bool:
    """Whether the geometry is a homography (PLANAR, PANORAMIC, PLANAR_OR_PANORAMIC)."""
    return geometry.config in _HOMOGRAPHY_CONFIGS


def is_verified(geometry: pycolmap.TwoViewGeometry, options: GeometryOptions | None = None) -> bool:
    """Whether COLMAP would keep this geometry: a model was found with enough inliers.

    COLMAP's matcher replaces a geometry with fewer than min_num_inliers inliers by an empty
    one; a pair failing this check should be written as rejected (None).
    """
    options = options or GeometryOptions()
    return (
        geometry.config not in _FAILED_CONFIGS
        and len(geometry.inlier_matches) >= options.min_num_inliers
    )


def _as_matches(matches: np.ndarray, num_points1: int, num_points2: int) -> np.ndarray:
    matches = np.asarray(matches)
    if matches.ndim != 2 or matches.shape[1] != 2 or not np.issubdtype(matches.dtype, np.integer):
        raise GeometryError(
            f"matches must be an integer array of shape (M, 2), got {matches.shape}"
        )
    # pycolmap does not bound-check match indices: an index past the keypoints segfaults.
    if len(matches) and (
        matches.min() < 0
        or matches[:, 0].max() >= num_points1
        or matches[:, 1].max() >= num_points2
    ):
        raise GeometryError(
            f"match indices out of range for {num_points1} and {num_points2} keypoints"
        )
    return np.ascontiguousarray(matches, dtype=np.uint32)

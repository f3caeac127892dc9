"""The per-pair decision: inliers and geometry from SC-Net's logits, or None (rejected).

Pure per pair: it reads nothing but its arguments, so tests call it without a database.
"""

from __future__ import annotations

import numpy as np
import pycolmap

from ..inputs import PairInput, PairReader
from ..two_view import (
    consistent_matches,
    estimate_geometry,
    explained_by_chance,
    geometry_from_inliers,
    is_homography,
    is_verified,
    prosac_fundamental_inliers,
)
from .options import VerifyOptions

# Share of a pruned-set homography's inliers that the model of all raw matches must
# explain to replace it (see prefer_full_set).
PLANAR_AGREEMENT = 0.9


def decide(
    reader: PairReader, item: PairInput, logits: np.ndarray, options: VerifyOptions
) -> pycolmap.TwoViewGeometry | None:
    """Inliers and geometry of one pair, or None when the pair fails: too few inliers, or
    so few for its number of matches that chance explains them (see the module docstring).

    A pair the network could not score (:func:`has_scores`) gets COLMAP's plain estimation
    on all its matches, under the same chance test."""
    if has_scores(logits):
        geometry = estimate_pair(reader, item, logits, options)
    else:
        geometry = unguided_geometry(reader, item, options)
    if geometry is None or explained_by_chance(
        geometry,
        int(item.valid.sum()),
        reader.camera(item.pair.image_id1),
        reader.camera(item.pair.image_id2),
        options.geometry.max_error_px,
        options.max_chance_probability,
    ):
        return None
    return geometry


def has_scores(logits: np.ndarray) -> bool:
    """Whether every logit is finite. Absurd input (keypoints at 1e30) makes the network answer
    NaN, which would compare false with every cut and order PROSAC's samples at random."""
    return bool(np.isfinite(logits).all())


def unguided_geometry(
    reader: PairReader, item: PairInput, options: VerifyOptions
) -> pycolmap.TwoViewGeometry | None:
    """COLMAP's own estimation on all the pair's usable matches, or None when it fails."""
    cameras = (reader.camera(item.pair.image_id1), reader.camera(item.pair.image_id2))
    matches = item.pair.matches[item.valid]
    if len(matches) < options.geometry.min_num_inliers:
        return None
    geometry = estimate_geometry(
        cameras[0], item.keypoints1, cameras[1], item.keypoints2, matches, options.geometry
    )
    return geometry if is_verified(geometry, options.geometry) else None


def estimate_pair(
    reader: PairReader, item: PairInput, logits: np.ndarray, options: VerifyOptions
) -> pycolmap.TwoViewGeometry | None:
    """The pair's geometry by the inlier mode, or None when it has too few inliers.

    threshold: pycolmap's estimator on the matches with logit > ``logit_threshold``, written
    with exactly those inliers. hybrid: the better of two network-guided hypotheses (see
    :func:`pruned_hypothesis` and :func:`ranked_hypothesis`), the one that explains more raw
    matches, which is how RANSAC itself ranks models.
    """
    cameras = (reader.camera(item.pair.image_id1), reader.camera(item.pair.image_id2))
    inputs = (cameras[0], item.keypoints1, cameras[1], item.keypoints2)
    if options.mode == "threshold":
        keep = (logits > options.logit_threshold) & item.valid
        if keep.sum() < options.geometry.min_num_inliers:
            return None
        geometry = geometry_from_inliers(*inputs, item.pair.matches[keep], options.geometry)
        return geometry if is_verified(geometry, options.geometry) else None
    hypotheses = [
        hypothesis
        for hypothesis in (
            pruned_hypothesis(inputs, item, logits, options),
            ranked_hypothesis(inputs, item, logits, options),
        )
        if hypothesis is not None
    ]
    return max(hypotheses, key=lambda g: explained_matches(g, item, options).sum(), default=None)


def pruned_hypothesis(
    inputs: tuple, item: PairInput, logits: np.ndarray, options: VerifyOptions
) -> pycolmap.TwoViewGeometry | None:
    """pycolmap's robust estimator on the matches with logit > ``prune_threshold``.

    A homography found there may give way to COLMAP's model of all raw matches
    (:func:`prefer_full_set`); the result is then completed by :func:`recollect`.
    """
    keep = (logits > options.prune_threshold) & item.valid
    if keep.sum() < options.geometry.min_num_inliers:
        return None
    geometry = estimate_geometry(*inputs, item.pair.matches[keep], options.geometry)
    if not is_verified(geometry, options.geometry):
        return None
    if is_homography(geometry):
        geometry = prefer_full_set(inputs, item, geometry, options)
    return recollect(inputs, item, geometry, options)


def ranked_hypothesis(
    inputs: tuple, item: PairInput, logits: np.ndarray, options: VerifyOptions
) -> pycolmap.TwoViewGeometry | None:
    """PROSAC over all matches in the network's order, then pycolmap on its inliers.

    No cut is needed: PROSAC draws its first samples from the most confident matches and
    widens the pool gradually, so it finds the model when the network ranks the true matches
    first even where a fixed cut keeps too many outliers for uniform sampling (a 7-point
    sample from a set with 20 % inliers is clean once in 80,000 draws). Completed by
    :func:`recollect`, so configuration and inliers are still COLMAP's.
    """
    usable = np.flatnonzero(item.valid)
    if len(usable) < options.geometry.min_num_inliers:
        return None
    ranked = item.pair.matches[usable[np.argsort(-logits[usable], kind="stable")]]
    inliers = prosac_fundamental_inliers(item.keypoints1, item.keypoints2, ranked, options.geometry)
    if inliers.sum() < options.geometry.min_num_inliers:
        return None
    geometry = estimate_geometry(*inputs, ranked[inliers], options.geometry)
    if not is_verified(geometry, options.geometry):
        return None
    return recollect(inputs, item, geometry, options)


def explained_matches(
    geometry: pycolmap.TwoViewGeometry, item: PairInput, options: VerifyOptions
) -> np.ndarray:
    """[M] bool: the usable raw matches the geometry explains within the RANSAC threshold."""
    explained = consistent_matches(
        geometry, item.keypoints1, item.keypoints2, item.pair.matches, options.geometry.max_error_px
    )
    return explained & item.valid


def recollect(
    inputs: tuple, item: PairInput, geometry: pycolmap.TwoViewGeometry, options: VerifyOptions
) -> pycolmap.TwoViewGeometry:
    """Every raw match the model explains, estimated once more.

    The hypothesis was found on a subset, which may lack true inliers the network was unsure
    of; on the nearly outlier-free set of explained matches pycolmap's estimate is COLMAP's
    for that one model. Kept only if it has at least as many inliers.
    """
    explained = explained_matches(geometry, item, options)
    refined = estimate_geometry(*inputs, item.pair.matches[explained], options.geometry)
    if is_verified(refined, options.geometry) and len(refined.inlier_matches) >= len(
        geometry.inlier_matches
    ):
        return refined
    return geometry


def prefer_full_set(
    inputs: tuple, item: PairInput, planar: pycolmap.TwoViewGeometry, options: VerifyOptions
) -> pycolmap.TwoViewGeometry:
    """COLMAP's geometry of all raw matches instead of a homography found on the pruned ones,
    when it explains nearly all of that homography's inliers (so it is not the outliers' model).

    An epipolar model wins outright: COLMAP calls a pair PLANAR when the homography's inliers
    are most of the epipolar model's, and pruning can drop the off-plane inliers the network
    is least sure of and tip that ratio; the facade of a 3D scene then looks planar and only
    the facade's matches would be kept. A homography wins when it has more inliers: it is the
    same plane, and in a nearly planar scene the consensus on all matches estimates it better
    than the consensus on a subset.
    """
    full = estimate_geometry(*inputs, item.pair.matches[item.valid], options.geometry)
    if not is_verified(full, options.geometry):
        return planar
    inliers = np.asarray(planar.inlier_matches)
    agree = consistent_matches(
        full, item.keypoints1, item.keypoints2, inliers, options.geometry.max_error_px
    )
    if agree.mean() < PLANAR_AGREEMENT:
        return planar
    if is_homography(full) and len(full.inlier_matches) <= len(inliers):
        return planar
    return full

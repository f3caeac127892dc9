"""The per-pair decision: inliers and geometry from SC-Net's logits, or None (rejected).

A pair whose matches are mostly inliers of one model, or too few to hold any model COLMAP
would keep, is decided before the network runs (:func:`decide_without_network`): there the
network's ranking has nothing to add, so only the other pairs cost a forward pass.

Pure per pair: it reads nothing but its arguments, so tests call it without a database.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pycolmap

from ..epipolar import sampson_error
from ..inputs import PairInput, PairReader
from ..two_view import (
    MIN_RANSAC_TRIALS,
    RANSAC_TRIALS_MULTIPLIER,
    consistent_matches,
    estimate_geometry,
    estimate_geometry_from_sample,
    explained_by_chance,
    geometry_from_inliers,
    is_homography,
    is_verified,
    usac_fundamental,
)
from .options import VerifyOptions

# A pair's geometry is estimated on the matches within this multiple of the RANSAC threshold
# of the fundamental matrix that found it (the cascade's probe, or the network-guided model):
# wide enough to hold the true matches that a slightly-off model puts just past the threshold,
# and it leaves the outliers out, as the network's cut would (docs/performance.md measures it).
MODEL_REACH = 2.0
# Where pycolmap's estimate on the matches near a network-guided model keeps fewer than this
# share of the model's inliers, and its model explains fewer raw matches than the guided model
# has inliers, the matches hardly fix a fundamental matrix (most of them on one plane: many F
# explain them, and pycolmap's samples settle on a worse one), and its own RANSAC on the
# network's cut is tried as well (docs/performance.md: indoor frames).
LOST_MODEL_SHARE = 0.8
# A pair whose best fundamental matrix explains fewer than this share of COLMAP's 15 inliers
# cannot be verified by any path; the share leaves room for OpenCV's and pycolmap's residuals
# to disagree at the threshold (docs/verification.md: the probes of the pairs either path
# verified).
HOPELESS_SHARE = 0.8
# Chance of missing a model of the minimum inlier count that a hopeless verdict accepts.
HOPELESS_MISS_PROBABILITY = 1e-3
# A pair the cascade decides (one model explains most of its matches) is estimated by pycolmap
# from a sample of this many of the matches near that model, and its inliers counted over all:
# on thousands of near-inliers pycolmap's local optimization, which refits on every inlier
# whenever a sample improves the model, is most of its time, and the sample fixes the same
# model (docs/performance.md). Pairs the network guides keep every match: there a sample cost
# accuracy.
DECISIVE_SAMPLE_MATCHES = 1500
# Matches of a minimal sample of the probe's fundamental matrix (7-point).
_SAMPLE_SIZE = 7


@dataclass(frozen=True)
class Decided:
    """A verdict the cascade reached without the network; ``geometry`` None rejects the pair."""

    geometry: pycolmap.TwoViewGeometry | None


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
    return geometry if passes_chance_test(reader, item, geometry, options) else None


def decide_without_network(
    reader: PairReader, item: PairInput, options: VerifyOptions
) -> Decided | None:
    """The cascade's verdict on a pair that needs no network, or None when it does.

    A probe of uniform samples looks for a fundamental matrix of all usable matches. When its
    inliers are at least ``options.decisive_inlier_ratio`` of them, uniform sampling has found
    the model (a 7-point sample of 60 % inliers is clean once in 36 draws) and a ranking
    cannot find a better one: :func:`model_geometry`. When the pair has so few matches that
    the probe can afford the samples that would find any model of COLMAP's minimum inlier
    count (a clean 7-point sample of 15 among 25 matches comes within 244 draws with
    probability 1 - 1e-3, among 40 within 6,621) and its best model stays below
    ``HOPELESS_SHARE`` of that count, no path can verify the pair: it is rejected (unrelated
    photos that kept a few ratio-test matches). Otherwise the network decides.
    """
    usable = item.pair.matches[item.valid]
    floor = options.geometry.min_num_inliers
    to_rule_out = _trials_to_find(floor, len(usable), HOPELESS_MISS_PROBABILITY)
    can_rule_out = to_rule_out <= options.geometry.max_num_trials
    trials = max(options.probe_max_trials, to_rule_out if can_rule_out else 0)
    probe = replace(options.geometry, max_num_trials=trials)
    matrix, inliers = usac_fundamental(
        item.keypoints1, item.keypoints2, usable, probe, ranked=False
    )
    if matrix is None:  # with at least 8 matches a model is always found: the probe failed
        return None
    if can_rule_out and inliers.sum() < HOPELESS_SHARE * floor:
        return Decided(None)
    if inliers.sum() < max(options.decisive_inlier_ratio * len(usable), floor):
        return None
    geometry = model_geometry(
        reader, item, matrix, inliers, options, sample_size=DECISIVE_SAMPLE_MATCHES
    )
    return Decided(geometry) if passes_chance_test(reader, item, geometry, options) else None


def _trials_to_find(inliers: int, matches: int, miss: float) -> int:
    """Uniform minimal samples that draw a clean one from ``inliers`` of ``matches`` with
    probability 1 - ``miss``; 0 when there are fewer matches than ``inliers`` (no model can
    have that many)."""
    if matches < inliers:
        return 0
    clean = (inliers / matches) ** _SAMPLE_SIZE
    return 1 if clean >= 1 else math.ceil(math.log(miss) / math.log1p(-clean))


def model_geometry(
    reader: PairReader,
    item: PairInput,
    matrix: np.ndarray,
    inliers: np.ndarray,
    options: VerifyOptions,
    *,
    sample_size: int | None = None,
) -> pycolmap.TwoViewGeometry | None:
    """The geometry of a pair whose fundamental ``matrix`` (``inliers`` over the usable
    matches) was found by OpenCV's USAC: the cascade's probe, or the network-guided model of
    :func:`estimate_pair`; None when pycolmap finds none that passes the inlier floor.

    pycolmap estimates the geometry on the matches within ``MODEL_REACH`` x the threshold of
    the matrix, which leaves the outliers out, so its configuration, E / F / H and pose are
    COLMAP's for that one model. Where that is a homography, an epipolar model of the matrix's
    own inliers replaces it when it explains more raw matches: COLMAP calls a facade scene
    PLANAR and would keep only the facade's matches.

    pycolmap's RANSAC stops where it would stop on holding a model with ``LOST_MODEL_SHARE``
    of the matrix's inliers, the least that does not count as losing the model (its multiple
    of the trials that draw one clean sample at that inlier ratio). Where it has not found one
    by then, its samples keep missing it (most matches on one plane, where a 7-point sample
    fixes no single F), and it would otherwise run on to its limit, most of a weak pair's time,
    for a model no better (docs/performance.md).

    With ``sample_size``, pycolmap estimates from at most that many of the matches and the
    inliers are counted over all (:func:`scnet_sfm.two_view.estimate_geometry_from_sample`).
    """
    usable = item.pair.matches[item.valid]
    inputs = estimation_inputs(reader, item)
    near = _sampson_below(matrix, item, MODEL_REACH * options.geometry.max_error_px)
    kept = math.ceil(LOST_MODEL_SHARE * inliers.sum())
    to_find = _trials_to_find(kept, int(near.sum()), 1 - options.geometry.confidence)
    stop = math.ceil(RANSAC_TRIALS_MULTIPLIER * to_find)
    trials = max(MIN_RANSAC_TRIALS, min(options.geometry.max_num_trials, stop))
    capped = replace(options.geometry, max_num_trials=trials)
    candidates = [estimate_geometry_from_sample(*inputs, usable[near], capped, sample_size)]
    if is_homography(candidates[0]):
        candidates.append(
            estimate_geometry_from_sample(*inputs, usable[inliers], options.geometry, sample_size)
        )
    verified = [g for g in candidates if is_verified(g, options.geometry)]
    if not verified:
        return None
    return max(verified, key=lambda g: explained_matches(g, item, options).sum())


def _sampson_below(matrix: np.ndarray, item: PairInput, max_error_px: float) -> np.ndarray:
    """Mask over the usable matches: Sampson distance to ``matrix`` below ``max_error_px``."""
    usable = item.pair.matches[item.valid]
    error = sampson_error(matrix, item.keypoints1[usable[:, 0]], item.keypoints2[usable[:, 1]])
    return np.nan_to_num(error, nan=np.inf) < max_error_px**2


def passes_chance_test(
    reader: PairReader,
    item: PairInput,
    geometry: pycolmap.TwoViewGeometry | None,
    options: VerifyOptions,
) -> bool:
    """Whether a geometry was found and chance could not have produced its inliers."""
    return geometry is not None and not explained_by_chance(
        geometry,
        int(item.valid.sum()),
        reader.camera(item.pair.image_id1),
        reader.camera(item.pair.image_id2),
        options.geometry.max_error_px,
        options.max_chance_probability,
    )


def estimation_inputs(reader: PairReader, item: PairInput) -> tuple:
    """(camera1, keypoints1, camera2, keypoints2): what every estimation of the pair starts
    with (:func:`scnet_sfm.two_view.estimate_geometry`'s first four arguments)."""
    camera1, camera2 = reader.camera(item.pair.image_id1), reader.camera(item.pair.image_id2)
    return camera1, item.keypoints1, camera2, item.keypoints2


def has_scores(logits: np.ndarray) -> bool:
    """Whether every logit is finite. Absurd input (keypoints at 1e30) makes the network answer
    NaN, which would compare false with every cut and order PROSAC's samples at random."""
    return bool(np.isfinite(logits).all())


def unguided_geometry(
    reader: PairReader, item: PairInput, options: VerifyOptions
) -> pycolmap.TwoViewGeometry | None:
    """COLMAP's own estimation on all the pair's usable matches, or None when it fails."""
    matches = item.pair.matches[item.valid]
    if len(matches) < options.geometry.min_num_inliers:
        return None
    geometry = estimate_geometry(*estimation_inputs(reader, item), matches, options.geometry)
    return geometry if is_verified(geometry, options.geometry) else None


def estimate_pair(
    reader: PairReader, item: PairInput, logits: np.ndarray, options: VerifyOptions
) -> pycolmap.TwoViewGeometry | None:
    """The pair's geometry by the inlier mode, or None when it has too few inliers.

    threshold: pycolmap's estimator on the matches with logit > ``logit_threshold``, written
    with exactly those inliers. hybrid: the network-guided fundamental matrix that explains
    more usable raw matches (:func:`guided_models`), estimated by pycolmap as the cascade's
    probe is (:func:`model_geometry`); where that estimate loses the model (fewer than
    ``LOST_MODEL_SHARE`` of its inliers, and fewer raw matches explained than it has inliers),
    also pycolmap's own RANSAC on the network's cut (:func:`cut_geometry`), and the one that
    explains more raw matches is written.
    """
    if options.mode == "threshold":
        keep = (logits > options.logit_threshold) & item.valid
        if keep.sum() < options.geometry.min_num_inliers:
            return None
        inputs = estimation_inputs(reader, item)
        geometry = geometry_from_inliers(*inputs, item.pair.matches[keep], options.geometry)
        return geometry if is_verified(geometry, options.geometry) else None
    models = guided_models(item, logits, options)
    if not models:
        return None
    matrix, inliers = max(models, key=lambda model: model[1].sum())
    if inliers.sum() < options.geometry.min_num_inliers:
        return None
    geometry = model_geometry(reader, item, matrix, inliers, options)
    if geometry is None or not _lost_model(geometry, item, inliers, options):
        return geometry
    fallback = cut_geometry(reader, item, logits, options)
    candidates = [g for g in (geometry, fallback) if g is not None]
    return max(candidates, key=lambda g: explained_matches(g, item, options).sum())


def _lost_model(
    geometry: pycolmap.TwoViewGeometry,
    item: PairInput,
    inliers: np.ndarray,
    options: VerifyOptions,
) -> bool:
    """Whether pycolmap's estimate lost the guided model of ``inliers``: it keeps fewer than
    ``LOST_MODEL_SHARE`` of them as its own, and its model explains fewer raw matches than
    there are of them."""
    if len(geometry.inlier_matches) >= LOST_MODEL_SHARE * inliers.sum():
        return False
    return explained_matches(geometry, item, options).sum() < inliers.sum()


def guided_models(
    item: PairInput, logits: np.ndarray, options: VerifyOptions
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Fundamental matrices found by OpenCV's USAC with SC-Net's guidance, each with its
    inliers over the usable matches: one from uniform samples of the matches the network
    keeps (logit > ``prune_threshold``), one from PROSAC over all matches in its order.

    The two fail differently. The cut needs no ranking, but where it keeps too many outliers
    uniform 7-point samples are hopeless (from 20 % inliers one in 80,000 is clean); PROSAC
    draws its first samples from the matches the network trusts most, so it finds the model
    when the ranking puts true matches first, whatever the cut keeps.
    """
    usable = np.flatnonzero(item.valid)
    kept = usable[logits[usable] > options.prune_threshold]
    ranked = usable[np.argsort(-logits[usable], kind="stable")]
    models = []
    for subset, is_ranked in ((kept, False), (ranked, True)):
        if len(subset) < options.geometry.min_num_inliers:
            continue
        matrix, _ = usac_fundamental(
            item.keypoints1,
            item.keypoints2,
            item.pair.matches[subset],
            options.geometry,
            ranked=is_ranked,
        )
        if matrix is not None:
            models.append((matrix, _sampson_below(matrix, item, options.geometry.max_error_px)))
    return models


def explained_matches(
    geometry: pycolmap.TwoViewGeometry, item: PairInput, options: VerifyOptions
) -> np.ndarray:
    """[M] bool: the usable raw matches the geometry explains within the RANSAC threshold."""
    explained = consistent_matches(
        geometry, item.keypoints1, item.keypoints2, item.pair.matches, options.geometry.max_error_px
    )
    return explained & item.valid


def cut_geometry(
    reader: PairReader, item: PairInput, logits: np.ndarray, options: VerifyOptions
) -> pycolmap.TwoViewGeometry | None:
    """pycolmap's robust estimator on the matches with logit > ``prune_threshold``, estimated
    once more on every usable raw match its model explains (kept when that has at least as
    many inliers: the cut may lack true matches the network was unsure of); None when no
    geometry passes the inlier floor."""
    kept = (logits > options.prune_threshold) & item.valid
    if kept.sum() < options.geometry.min_num_inliers:
        return None
    inputs = estimation_inputs(reader, item)
    geometry = estimate_geometry(*inputs, item.pair.matches[kept], options.geometry)
    if not is_verified(geometry, options.geometry):
        return None
    explained = explained_matches(geometry, item, options)
    refined = estimate_geometry(*inputs, item.pair.matches[explained], options.geometry)
    if is_verified(refined, options.geometry) and len(refined.inlier_matches) >= len(
        geometry.inlier_matches
    ):
        return refined
    return geometry

"""SC-Net verification of a COLMAP database: raw matches in, two-view geometries out.

``verify_database(path, VerifyOptions()) -> VerifyReport`` reads every matched pair, scores its
matches with SC-Net in batches, decides the inliers, estimates the geometry with pycolmap and
writes one ``TwoViewGeometry`` per accepted pair (a rejected pair gets none). Raw matches are
never touched. Writes go in one transaction per batch and a sidecar journal records finished
pairs, so an interrupted run leaves a consistent database and a re-run resumes.

Inlier modes:
- ``threshold``: the paper's rule, logit > ``logit_threshold``; pycolmap then estimates E / F / H
  and the configuration on those inliers only.
- ``hybrid``: two hypotheses guided by SC-Net, pycolmap's robust estimator on the matches
  it keeps (logit > ``prune_threshold``, a looser cut) and PROSAC over all matches in its
  order; the one that explains more raw matches is completed with every raw match it
  explains, so the final inliers agree with one geometric model.

In both modes a geometry is kept only if chance could not have produced it: random matches would
reach its inlier count with probability below ``max_chance_probability`` (see
:func:`scnet_sfm.geometry.chance_log10_probability`). COLMAP's own floor is a fixed 15 inliers,
which hundreds of mutual-nearest-neighbour matches between unrelated images pass.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pycolmap
import torch

from . import colmap
from .colmap import ColmapDatabase, ImagePair
from .config import from_mapping
from .device import check_device_name, resolve_device
from .errors import ConfigError, DatabaseError, WeightsError
from .model.scnet import SCNet
from .model.weights import default_weights_path, load_weights
from .two_view import (
    GeometryOptions,
    consistent_matches,
    estimate_geometry,
    explained_by_chance,
    geometry_from_inliers,
    is_homography,
    is_verified,
    normalize_keypoints,
    prosac_fundamental_inliers,
)

MIN_CORRESPONDENCES = 8  # the 8-point minimum: fewer matches cannot define a geometry
# Share of a pruned-set homography's inliers that the model of all raw matches must
# explain to replace it (see prefer_full_set).
PLANAR_AGREEMENT = 0.9
MODES = ("hybrid", "threshold")
PairCallback = Callable[["PairInput", np.ndarray, "pycolmap.TwoViewGeometry | None"], None]


@dataclass(frozen=True)
class VerifyOptions:
    """Options of :func:`verify_database`.

    Attributes:
        weights: SC-Net weights file; None uses the weights shipped with the package.
        device: ``auto`` (CUDA when available), ``cpu`` or ``cuda``.
        batch_size: pairs per forward pass and per database transaction.
        mode: ``hybrid`` (default, see README for the measurements) or ``threshold``.
        logit_threshold: inlier cut of the ``threshold`` mode (paper: 0).
        prune_threshold: keep cut of the ``hybrid`` mode's pruned hypothesis; below 0 so that
            borderline inliers reach the robust estimator, which then decides (the PROSAC
            hypothesis uses the network's order instead, no cut).
        geometry: pycolmap estimation options (COLMAP's defaults: 15 inliers, 4 px).
        max_chance_probability: a geometry whose inlier count random matches would reach with
            at least this probability is rejected; 1 turns the test off (COLMAP's behaviour).
            1e-10 per model leaves about 1e-6 after RANSAC's 10,000 hypotheses; chosen on the
            held-apart development scenes (README, model card).
        overwrite: re-verify pairs this tool already verified.
        dry_run: score and estimate but write nothing.
        backup: copy the database before changing it in place.
        output: write into a copy at this path instead of changing the input.
        progress: show a progress bar on stderr.
        num_threads: threads for pycolmap's estimation (it releases the GIL); 0 = all cores.
    """

    weights: Path | None = None
    device: str = "auto"
    batch_size: int = 16
    mode: str = "hybrid"
    logit_threshold: float = 0.0
    prune_threshold: float = -2.0
    geometry: GeometryOptions = field(default_factory=GeometryOptions)
    max_chance_probability: float = 1e-10
    overwrite: bool = False
    dry_run: bool = False
    backup: bool = True
    output: Path | None = None
    progress: bool = True
    num_threads: int = 0

    @classmethod
    def from_dict(cls, values: dict) -> VerifyOptions:
        """From a mapping such as ``configs/verify/*.yaml``; unknown keys are rejected."""
        return from_mapping(cls, values)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be at least 1, got {self.batch_size}")
        if not 0 < self.max_chance_probability <= 1:
            raise ConfigError(
                f"max_chance_probability must be in (0, 1], got {self.max_chance_probability}"
            )
        if self.num_threads < 0:
            raise ConfigError(f"num_threads must be >= 0 (0 = all cores), got {self.num_threads}")
        check_device_name(self.device)


@dataclass
class VerifyReport:
    """What a run did; ``to_dict`` gives the ``--json`` summary."""

    database: str
    pairs_total: int = 0
    pairs_skipped: int = 0
    pairs_verified: int = 0
    pairs_rejected: int = 0
    inliers: int = 0
    matches: int = 0
    seconds: float = 0.0
    dry_run: bool = False
    backup: str | None = None
    mode: str = "hybrid"
    device: str = "cpu"

    @property
    def pairs_per_second(self) -> float:
        processed = self.pairs_verified + self.pairs_rejected
        return processed / self.seconds if self.seconds > 0 else 0.0

    def to_dict(self) -> dict:
        return {**asdict(self), "pairs_per_second": round(self.pairs_per_second, 3)}

    def summary(self) -> str:
        return (
            f"{self.pairs_verified} pairs verified, {self.pairs_rejected} rejected, "
            f"{self.pairs_skipped} skipped (already verified) of {self.pairs_total}; "
            f"{self.inliers} inliers of {self.matches} matches; "
            f"{self.seconds:.1f} s, {self.pairs_per_second:.1f} pairs/s"
            + (" (dry run: nothing written)" if self.dry_run else "")
        )


@dataclass(frozen=True)
class PairInput:
    """One pair ready for scoring: normalized correspondences and the matches behind them."""

    pair: ImagePair
    corr: np.ndarray  # [M, 4] float32
    valid: np.ndarray  # [M] bool: both keypoints could be normalized
    keypoints1: np.ndarray  # [K1, 2] pixel keypoints of image 1 (all of them)
    keypoints2: np.ndarray  # [K2, 2]


def load_model(weights: Path | None, device: torch.device) -> SCNet:
    path = weights or default_weights_path()
    if path is None:
        raise WeightsError("this scnet-sfm build ships no default weights; pass --weights FILE")
    return load_weights(path, device=device)


def score_pairs(model: SCNet, inputs: list[PairInput], device: torch.device) -> list[np.ndarray]:
    """Inlier logits for each pair, scored whole (no match dropped). Returns [M_i] arrays.

    Pairs are sorted by size and padded with a mask within a forward pass; the model is
    invariant to that padding.
    """
    logits: list[np.ndarray | None] = [None] * len(inputs)
    order = sorted(range(len(inputs)), key=lambda i: len(inputs[i].corr))
    longest = max((len(inputs[i].corr) for i in order), default=0)
    corr = torch.zeros(len(order), longest, 4)
    mask = torch.zeros(len(order), longest, dtype=torch.bool)
    for row, index in enumerate(order):
        count = len(inputs[index].corr)
        corr[row, :count] = torch.from_numpy(inputs[index].corr)
        mask[row, :count] = True
    with torch.inference_mode():
        out = model(corr.to(device), mask.to(device))["logits"].float().cpu().numpy()
    for row, index in enumerate(order):
        logits[index] = out[row, : len(inputs[index].corr)]
    return logits


class PairReader:
    """Reads pairs as model inputs: matched keypoints normalized through their cameras."""

    def __init__(self, db: ColmapDatabase, cache_size: int = 64):
        self.db = db
        self.cache_size = cache_size
        self._normalized: OrderedDict[int, np.ndarray] = OrderedDict()

    def camera(self, image_id: int) -> pycolmap.Camera:
        return self.db.camera_of(image_id)

    def keypoints(self, image_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(pixel [K, 2], normalized [K, 2]); a bounded LRU cache, as pairs share images."""
        pixels = self.db.keypoints(image_id)
        if image_id in self._normalized:
            self._normalized.move_to_end(image_id)
        else:
            self._normalized[image_id] = normalize_keypoints(self.camera(image_id), pixels)
            if len(self._normalized) > self.cache_size:
                self._normalized.popitem(last=False)
        return pixels, self._normalized[image_id]

    def read(self, pair: ImagePair) -> PairInput:
        pixels1, normalized1 = self.keypoints(pair.image_id1)
        pixels2, normalized2 = self.keypoints(pair.image_id2)
        i1, i2 = pair.matches[:, 0], pair.matches[:, 1]
        corr = np.hstack([normalized1[i1], normalized2[i2]]).astype(np.float32)
        # cam_from_img gives NaN where a distortion model cannot be inverted: such a match can
        # only be an outlier, so it enters the model at the origin and is never kept.
        valid = np.isfinite(corr).all(axis=1)
        corr[~valid] = 0.0
        return PairInput(pair, corr, valid, pixels1, pixels2)


def decide_geometry(
    reader: PairReader, item: PairInput, logits: np.ndarray, options: VerifyOptions
) -> pycolmap.TwoViewGeometry | None:
    """Inliers and geometry of one pair, or None when the pair fails: too few inliers, or
    so few for its number of matches that chance explains them (see the module docstring)."""
    geometry = estimate_pair(reader, item, logits, options)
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


def batches(items: list, size: int) -> Iterator[list]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


def prepare_target(path: Path, options: VerifyOptions, scratch: Path) -> tuple[Path, str | None]:
    """The database to work on and the backup made, if any.

    pycolmap writes the file header whenever it opens a database, so a dry run works on a
    scratch copy (with the journal, to report what a real run would skip).
    """
    if options.dry_run:
        target = scratch / path.name
        colmap.copy_database(path, target)
        journal = colmap.journal_path(path)
        if journal.exists():
            shutil.copyfile(journal, colmap.journal_path(target))
        return target, None
    if options.output is not None:
        if options.output.exists():
            raise DatabaseError(f"--output {options.output} exists; choose a new path")
        colmap.copy_database(path, options.output)
        return options.output, None
    if not options.backup:
        return path, None
    return path, str(colmap.backup_database(path))


def verify_database(
    path: str | Path,
    options: VerifyOptions | None = None,
    on_pair: PairCallback | None = None,
) -> VerifyReport:
    """Verify every matched pair of a COLMAP database with SC-Net. See the module docstring.

    ``on_pair(item, logits, geometry)`` is called for each scored pair (e.g. to log it to
    rerun). Input a user must fix raises DatabaseError / WeightsError before anything is
    written, and leaves the database byte-identical.
    """
    options = options or VerifyOptions()
    path = Path(path)
    start = time.perf_counter()
    colmap.check_database(path)
    colmap.check_keypoints(path)
    device = resolve_device(options.device)
    model = load_model(options.weights, device)
    with tempfile.TemporaryDirectory(prefix="scnet-sfm-") as scratch:
        target, backup = prepare_target(path, options, Path(scratch))
        report = VerifyReport(
            database=str(path if options.dry_run else target),
            dry_run=options.dry_run,
            backup=backup,
            mode=options.mode,
            device=str(device),
        )
        if options.overwrite and not options.dry_run:
            colmap.reset_journal(target)
        with ColmapDatabase(target) as db:
            run_batches(db, model, options, device, report, on_pair)
    report.seconds = time.perf_counter() - start
    return report


def run_batches(db, model, options, device, report, on_pair) -> None:
    """Verify the pairs not yet done, one transaction (and journal line) per batch."""
    reader = PairReader(db)
    pair_ids = db.pair_ids()
    done = set() if options.overwrite else db.completed_pair_ids()
    todo = [pair_id for pair_id in pair_ids if pair_id not in done]
    report.pairs_total = len(pair_ids)
    report.pairs_skipped = len(pair_ids) - len(todo)
    threads = options.num_threads or os.cpu_count() or 1
    with progress_bar(len(todo), options.progress) as progress, ThreadPoolExecutor(threads) as pool:
        for chunk_ids in batches(todo, options.batch_size):
            chunk = list(db.iter_pairs(chunk_ids))
            results = verify_chunk(model, reader, chunk, options, device, on_pair, pool)
            if not options.dry_run:
                items = [(p.image_id1, p.image_id2, g) for p, g in results]
                colmap.append_journal(db.path, db.write_geometries(items))
            for pair, geometry in results:
                report.matches += len(pair.matches)
                if geometry is None:
                    report.pairs_rejected += 1
                else:
                    report.pairs_verified += 1
                    report.inliers += len(geometry.inlier_matches)
            progress.update(len(chunk_ids))


def verify_chunk(model, reader, chunk, options, device, on_pair, executor: ThreadPoolExecutor):
    """Score one batch of pairs and decide each; returns [(ImagePair, geometry or None)].

    Pairs are decided in parallel threads (pycolmap's estimator releases the GIL, and each
    estimation is seeded, so results do not depend on the thread count); ``on_pair`` runs in
    this thread, in pair order.
    """
    scorable = [p for p in chunk if len(p.matches) >= MIN_CORRESPONDENCES]
    inputs = [reader.read(p) for p in scorable]
    logits = score_pairs(model, inputs, device) if inputs else []
    geometries = list(
        executor.map(
            lambda item, pair_logits: decide_geometry(reader, item, pair_logits, options),
            inputs,
            logits,
        )
    )
    decided = {}
    for item, pair_logits, geometry in zip(inputs, logits, geometries, strict=True):
        decided[item.pair.pair_id] = geometry
        if on_pair is not None:
            on_pair(item, pair_logits, geometry)
    return [(p, decided.get(p.pair_id)) for p in chunk]


def progress_bar(total: int, enabled: bool):
    """A tqdm bar on stderr (a context manager)."""
    from tqdm import tqdm

    return tqdm(total=total, unit="pair", desc="verify", disable=not enabled, leave=False)

"""The view-graph stage: reject verified pairs whose relative rotation the rest of the graph
contradicts (repeated facades, doppelgangers, unrelated photos with shared texture).

A pair judged alone can be geometrically valid and still wrong. Across the graph it shows:
the relative rotations around a cycle of true pairs compose to the identity (Zach et al., CVPR
2010), and true pairs agree with one set of global camera rotations (GLOMAP, ECCV 2024). Two
functions, used in this order:

- :func:`read_view_graph` reads the verified pairs of a database and recomputes their
  relative rotations with focal lengths calibrated from the F matrices of the whole graph
  (``pycolmap.calibrate_view_graph``, run on a scratch database). Rotations from COLMAP's
  guessed focal (1.2 x the image size) are off by tens of degrees on some pairs, which the
  graph reads as contradictions: on 1,035 true pairs with a focal 40 % off, 279 were cut
  before calibration and none after.
- :func:`reject_inconsistent_pairs` decides, without a database:

  1. Loop constraints (Zach, Klopschitz and Pollefeys, CVPR 2010). Each pair is right or
     wrong, and a triangle of right pairs closes to within noise, while one with a wrong pair
     closes no better than a random rotation. Mean-field inference over all triangles gives
     each pair's belief (probability of being right): a triangle that fails counts against a
     pair only as far as its two other pairs are believed. So a pair whose failing triangles
     all run through doubtful pairs keeps its prior (the single true pair of a landmark seen
     twice, matched to many others), while several pairs that cannot all be right because
     strong pairs between their other ends close (many photos of one landmark matched to
     one photo of another) all lose it.
  2. Rotation averaging (``pycolmap.run_rotation_averaging``: L1, then IRLS, each pair's
     residual weighed by its ``GraphPair.weight``) on each connected component of the
     believed pairs, and GLOMAP's filter: a pair is kept when its
     relative rotation is within a threshold of what the global rotations predict (the
     larger of ``max_rotation_error_deg`` and ``rotation_error_scale`` x the median error of
     the kept pairs: rotations of internet photos with guessed focal lengths are off by
     several degrees, Strecha's by a fraction of one). A pair that its triangles confirm
     (``confirmed_belief``) is kept up to ``max_confirmed_rotation_error_deg`` (a wide
     baseline with few inliers is 10-20 degrees off and still closes its triangles; a
     doppelganger block that closes its own is off by far more) as ``loose``, and
     re-verified like a rejected pair (below). Every pair is measured, so a true pair that
     the beliefs doubted comes back. Averaging and filtering repeat until nothing changes.
  3. The beliefs may be wrong, so averaging also starts from all pairs, and the outcome that
     keeps more pair weight wins. Where the other keeps nearly as much
     (``dispute_weight_share``), the pairs they decide differently are reported as disputed:
     the graph could not settle them.

  A pair is off the averaged rotations when it is wrong, and also when its matches are right
  but its pose is not (little parallax, most matches on one plane: pycolmap's F or H then
  fits several motions). :func:`keep_agreeing_pairs` tells them apart from the database: the
  inliers of the second kind still fit the predicted rotation with one translation. It runs
  after :func:`reverify_rejected`, whose new geometry (its pose agrees with the graph) is the
  better outcome where there is one.

  A pair on no cycle of the kept pairs (a bridge) cannot disagree with any rotations and is
  kept, unless its belief is below one half: then nothing is left that could confirm it.

  Last, :func:`recover_unverified` gives a geometry to pairs that pairwise verification
  rejected and whose raw matches hold a set that agrees with the rotation the averaged
  rotations predict (a wide baseline with a few percent of true matches).

What rotations cannot see or settle:
- a repeated structure seen under the same rotation (a facade shifted by one window bay):
  that needs translations or tracks;
- a wrong pair that is a bridge (the only link between two landmarks);
- a block of mutually consistent wrong pairs that outweighs the true pairs on the cycles
  through it (where the block weighs less, averaging finds the truth, as tests/test_graph.py
  shows, also for a block of many weak pairs);
- a loop without chords (each image matched only to the next) closed by a wrong pair:
  averaging spreads the loop's error over all its pairs, and they all go once their share
  exceeds the threshold;
- rotations from focal lengths that calibration cannot recover (see :func:`read_view_graph`).
"""

from __future__ import annotations

import copy
import tempfile
from collections import Counter
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pycolmap
from threadpoolctl import threadpool_limits

from ..colmap import ColmapDatabase
from ..errors import ConfigError, GeometryError
from ..two_view import GeometryOptions, estimate_geometry, explained_by_chance, is_verified

# Why a pair was kept or rejected (GraphVerdict.reason).
CONSISTENT = "consistent"  # kept: on a cycle of kept pairs and agrees with the rotations
BRIDGE = "bridge"  # kept: on no cycle of kept pairs, so no rotation can contradict it
UNJUDGED = "unjudged"  # kept: rotation averaging failed on its component
LOOSE = "loose"  # kept: its triangles confirm it, but it is off the averaged rotations
AGREEING = "agreeing"  # kept: its rotation is off, but its inliers fit the averaged rotations
RECOVERED = "recovered"  # added: pairwise verification rejected it, its graph-guided model passes
ROTATION = "rotation"  # rejected: disagrees with the averaged rotations
UNSUPPORTED = "unsupported"  # rejected: its triangles contradict it, no kept cycle confirms it

_CALIBRATED = pycolmap.TwoViewGeometryConfiguration.CALIBRATED


@dataclass(frozen=True)
class GraphOptions:
    """Settings of the view-graph stage.

    Attributes:
        cycle_noise_deg: per-axis spread of a triangle of right pairs: its cycle error (the
            angle of R_ac^T R_bc R_ab) follows a Maxwell distribution of this scale.
        cycle_outlier_share: share of triangles of right pairs that fail all the same (a
            rotation spoilt by a bad focal length or a near-degenerate pair). It bounds what
            one failing triangle can say against a pair.
        correlated_wrong_share: share of the triangles with a wrong pair whose error is not a
            random rotation but spread around the identity: wrong pairs from one photo to
            neighbouring views of another place share their error, so their triangles close
            to within tens of degrees (Photo Tourism: 17.7 degrees for two such pairs and the
            true pair between their other ends).
        correlated_wrong_spread_deg: the per-axis spread of those.
        prior_right: belief in a pair before its triangles are read: it passed the pairwise
            test. A pair whose belief ends below one half is doubted.
        max_triangles_per_pair: a pair votes with at most this many triangles (those through
            its strongest neighbours), which bounds the work on dense graphs.
        max_rotation_error_deg: a pair on a cycle is kept when its relative rotation is within
            this angle of the averaged global rotations (GLOMAP's default: 10), or within
            ``rotation_error_scale`` x the median error of the kept pairs where that is more.
        rotation_error_scale: see ``max_rotation_error_deg``.
        confirmed_belief: a pair with at least this belief is confirmed by its triangles...
        max_confirmed_rotation_error_deg: ...and kept up to this rotation error (a wide
            baseline with few inliers: Strecha fountain-P11's 0-10, 19 inliers, 13 degrees).
        max_iterations: rounds of rotation averaging and filtering (GLOMAP runs 2).
        l1_iterations: L1 rounds of pycolmap's rotation averaging before its IRLS. GLOMAP's 5
            leave images where a wrong pair of the spanning tree that starts the averaging put
            them: on 1,000 images with 10,000 pairs, 30 % of them wrong, 5 rounds cut 114 of
            6,943 true pairs and 20 rounds none (tests/test_graph.py).
        calibrate: calibrate focal lengths before reading rotations (:func:`read_view_graph`).
        calibration_start: calibration starts from this multiple of each camera's focal
            length. COLMAP's guess (1.2 x the image size) lies above most real focal lengths,
            and started there pycolmap's calibration can stop in a minimum near it (Strecha:
            1,670 px or the guess itself against a true 1,380; started at 0.6 x, 1,345-1,387).
        min_calibration_pairs: a camera takes its calibrated focal length only when it is in
            at least this many verified pairs, else it keeps the database's. A photo matched
            to one or two others leaves its focal length to the noise of as many F matrices
            (docs/verification.md).
        max_calibrated_closure_ratio: the calibrated cameras are kept where the triangles of
            pairs close within ``max_rotation_error_deg`` with them and at most this factor
            worse than with the database's cameras (their 25th-percentile cycle error: a
            measure of the true triangles); elsewhere the cameras that close them better.
        min_agreeing_share: a pair whose rotation disagrees with the averaged rotations is
            kept when at least this share of its own inliers fits them with one translation
            (:func:`keep_agreeing_pairs`): its matches are right and only its pairwise pose is
            not (little parallax, a plane). docs/verification.md measures the share on true
            and wrong pairs.
        dispute_weight_share: the averagings from the believed pairs and from all pairs
            (:func:`reject_inconsistent_pairs`, step 3) can end in different worlds, and the
            one that keeps more pair weight wins. Where the other keeps at least this share of
            the winner's weight, the graph holds two near-equal explanations (a symmetric
            building, a doppelganger block as heavy as the true pairs around it) and the
            choice is close to a guess: the pairs the two decide differently are reported as
            disputed (``GraphDecision.disputed``), so that a user can check those images.
        seed: random seed of pycolmap's rotation averaging, for repeatable decisions.
    """

    cycle_noise_deg: float = 5.0
    cycle_outlier_share: float = 0.2
    correlated_wrong_share: float = 0.3
    correlated_wrong_spread_deg: float = 30.0
    prior_right: float = 0.6
    max_triangles_per_pair: int = 50
    max_rotation_error_deg: float = 10.0
    rotation_error_scale: float = 4.0
    confirmed_belief: float = 0.99
    max_confirmed_rotation_error_deg: float = 30.0
    max_iterations: int = 3
    l1_iterations: int = 20
    calibrate: bool = True
    calibration_start: float = 0.6
    min_calibration_pairs: int = 3
    max_calibrated_closure_ratio: float = 3.0
    min_agreeing_share: float = 0.8
    dispute_weight_share: float = 0.9
    seed: int = 0

    def __post_init__(self) -> None:
        positive = {
            "cycle_noise_deg": self.cycle_noise_deg,
            "correlated_wrong_spread_deg": self.correlated_wrong_spread_deg,
            "max_rotation_error_deg": self.max_rotation_error_deg,
            "rotation_error_scale": self.rotation_error_scale,
            "max_confirmed_rotation_error_deg": self.max_confirmed_rotation_error_deg,
            "calibration_start": self.calibration_start,
            "max_calibrated_closure_ratio": self.max_calibrated_closure_ratio,
        }
        for name, value in positive.items():
            if not value > 0:
                raise ConfigError(f"{name} must be > 0, got {value}")
        open_unit = {
            "cycle_outlier_share": self.cycle_outlier_share,
            "correlated_wrong_share": self.correlated_wrong_share,
            "prior_right": self.prior_right,
            "confirmed_belief": self.confirmed_belief,
            "min_agreeing_share": self.min_agreeing_share,
            "dispute_weight_share": self.dispute_weight_share,
        }
        for name, value in open_unit.items():
            if not 0 < value < 1:
                raise ConfigError(f"{name} must be in (0, 1), got {value}")
        at_least_one = {
            "max_triangles_per_pair": self.max_triangles_per_pair,
            "max_iterations": self.max_iterations,
            "l1_iterations": self.l1_iterations,
            "min_calibration_pairs": self.min_calibration_pairs,
        }
        for name, value in at_least_one.items():
            if value < 1:
                raise ConfigError(f"{name} must be >= 1, got {value}")


@dataclass(frozen=True)
class GraphPair:
    """One verified pair as the graph sees it.

    Attributes:
        pair_id: COLMAP pair id of (image_id1, image_id2).
        image_id1: the smaller image id.
        image_id2: the larger image id.
        rotation: cam2_from_cam1 rotation (x2 = R x1 for directions): a (3, 3) matrix or a
            ``pycolmap.Rotation3d``; stored as a (3, 3) float64 array.
        num_inliers: inlier matches of the pair's geometry.
        confidence: trust in the pair in (0, 1], e.g. SC-Net's share of confident inliers.
        calibrated: whether ``rotation`` comes from calibrated focal lengths (information
            only; the decision does not read it).
    """

    pair_id: int
    image_id1: int
    image_id2: int
    rotation: np.ndarray
    num_inliers: int
    confidence: float = 1.0
    calibrated: bool = False

    def __post_init__(self) -> None:
        pair = f"pair {self.pair_id} ({self.image_id1}, {self.image_id2})"
        if pycolmap.image_pair_to_pair_id(self.image_id1, self.image_id2) != self.pair_id or (
            self.image_id1 >= self.image_id2
        ):
            raise GeometryError(f"{pair}: image ids must be in stored order and match the id")
        rotation = self.rotation
        if isinstance(rotation, pycolmap.Rotation3d):
            rotation = rotation.matrix()
        rotation = np.asarray(rotation, dtype=np.float64)
        if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6):
            raise GeometryError(f"{pair}: rotation must be a (3, 3) rotation matrix")
        object.__setattr__(self, "rotation", rotation)  # frozen: the one normalization
        if self.num_inliers < 1 or not 0 < self.confidence <= 1:
            raise GeometryError(
                f"{pair}: needs num_inliers >= 1 and confidence in (0, 1], got "
                f"{self.num_inliers} and {self.confidence}"
            )

    @property
    def weight(self) -> float:
        """confidence x sqrt(num_inliers): a rotation's precision grows as the square root of
        its inliers, and a linear count would let one pair with thousands of repeated-texture
        inliers outvote several true pairs."""
        return self.confidence * float(np.sqrt(self.num_inliers))


@dataclass(frozen=True)
class GraphVerdict:
    """Why one pair was kept or rejected.

    Attributes:
        pair_id: the pair.
        kept: whether it stays verified.
        reason: ``consistent``, ``bridge``, ``unjudged``, ``loose`` or ``agreeing`` (kept);
            ``rotation`` or ``unsupported`` (rejected); ``recovered`` (a pair pairwise
            verification rejected, added: :func:`recover_unverified`); see the module
            docstring.
        num_triangles: triangles it is in.
        belief: probability that it is right given its triangles (``prior_right`` without
            any; NaN for a recovered pair, which was not in the graph).
        rotation_error_deg: angle between its rotation and the averaged global rotations; NaN
            when no averaging covered both images, and for a recovered pair.
        averaged_rotation: (3, 3) cam2_from_cam1 that the averaged global rotations predict,
            None where ``rotation_error_deg`` is NaN. A rejected pair's matches that agree
            with it are the true minority a doppelganger model may have outvoted.
    """

    pair_id: int
    kept: bool
    reason: str
    num_triangles: int
    belief: float
    rotation_error_deg: float
    averaged_rotation: np.ndarray | None


@dataclass(frozen=True)
class GraphDecision:
    """The stage's verdicts, one per input pair in input order, the rotation error up to
    which a pair agreed with the averaged rotations, and the averaged rotations themselves.

    Attributes:
        verdicts: one per pair, then one per recovered pair (:func:`with_recovered`).
        max_rotation_error_deg: the agreement threshold of the final round.
        placed: by image id, (component, (3, 3) cam_from_world rotation) of each image that
            the final averaging placed; a component is joined by kept pairs on cycles, so two
            images only a bridge joins (one pair that nothing confirms: between two
            landmarks, say) are in different ones, whose rotations are unrelated.
        disputed: pair ids that an outcome of nearly the winner's pair weight decided the
            other way (``GraphOptions.dispute_weight_share``): two explanations of the graph
            that it could not tell apart.
    """

    verdicts: tuple[GraphVerdict, ...]
    max_rotation_error_deg: float = GraphOptions.max_rotation_error_deg
    placed: Mapping[int, tuple[int, np.ndarray]] = field(default_factory=dict)
    disputed: frozenset[int] = frozenset()

    def predicted_rotation(self, image_id1: int, image_id2: int) -> np.ndarray | None:
        """(3, 3) cam2_from_cam1 that the averaged rotations predict for any two images, None
        unless one averaging placed both."""
        first, second = self.placed.get(image_id1), self.placed.get(image_id2)
        if first is None or second is None or first[0] != second[0]:
            return None
        return second[1] @ first[1].T

    @property
    def disputed_image_ids(self) -> frozenset[int]:
        """Images in a disputed pair: the ones whose poses a user should check."""
        return frozenset(i for p in self.disputed for i in pycolmap.pair_id_to_image_pair(p))

    @property
    def rejected_pair_ids(self) -> frozenset[int]:
        """Pairs that lose their two-view geometry."""
        return frozenset(v.pair_id for v in self.verdicts if not v.kept)

    def counts(self) -> dict[str, int]:
        """Number of pairs per reason, for summaries."""
        counts: dict[str, int] = {}
        for verdict in self.verdicts:
            counts[verdict.reason] = counts.get(verdict.reason, 0) + 1
        return counts


@dataclass(frozen=True)
class _Graph:
    """Pairs as arrays over nodes 0..N-1 (images in ascending id order, so node1 < node2).

    Attributes:
        image_ids: (N,) image id of each node.
        node1, node2: (E,) nodes of each pair.
        rotations: (E, 3, 3) cam2_from_cam1.
        weights: (E,) GraphPair.weight.
    """

    image_ids: np.ndarray
    node1: np.ndarray
    node2: np.ndarray
    rotations: np.ndarray
    weights: np.ndarray

    @classmethod
    def from_pairs(cls, pairs: Sequence[GraphPair]) -> _Graph:
        pair_ids = [pair.pair_id for pair in pairs]
        if len(set(pair_ids)) != len(pair_ids):
            raise GeometryError("each pair may appear only once in the view graph")
        ids1 = np.array([pair.image_id1 for pair in pairs], dtype=np.int64)
        ids2 = np.array([pair.image_id2 for pair in pairs], dtype=np.int64)
        image_ids, nodes = np.unique(np.concatenate([ids1, ids2]), return_inverse=True)
        rotations = np.array([pair.rotation for pair in pairs], dtype=np.float64)
        weights = np.array([pair.weight for pair in pairs], dtype=np.float64)
        return cls(image_ids, nodes[: len(pairs)], nodes[len(pairs) :], rotations, weights)

    @property
    def num_nodes(self) -> int:
        return len(self.image_ids)

    @property
    def num_edges(self) -> int:
        return len(self.node1)


def reject_inconsistent_pairs(
    pairs: Sequence[GraphPair], options: GraphOptions | None = None
) -> GraphDecision:
    """Decide which verified pairs the view graph contradicts (see the module docstring).

    Pure: reads nothing but its arguments.

    Args:
        pairs: the verified pairs, each once.
        options: thresholds (defaults: GraphOptions()).

    Returns:
        One verdict per pair, in the order of ``pairs``.
    """
    options = options or GraphOptions()
    if not pairs:
        return GraphDecision(())
    graph = _Graph.from_pairs(pairs)
    triangles = _triangles(graph, options.max_triangles_per_pair)
    belief = _beliefs(graph, triangles, _cycle_errors(graph.rotations, triangles), options)
    # pycolmap's rotation averaging parallelizes with OpenMP, whose threads spin while they
    # wait for work: on a busy 2-core machine that made averaging 1,000 images 20x slower
    # (65 s against 3.6 s), and one thread is fast enough at this size. Limited once here:
    # each limit scans the loaded libraries (5 ms), and averaging runs once per component.
    with threadpool_limits(1, user_api="openmp"):
        result, disputed = _decide(graph, belief, options)
    bridges = _bridges(graph, result.kept)  # kept pairs on no cycle of kept pairs
    reasons = _reasons(result, bridges)
    num_triangles = np.bincount(triangles.ravel(), minlength=graph.num_edges)
    verdicts = tuple(
        GraphVerdict(
            pair.pair_id,
            bool(result.kept[e]),
            reasons[e],
            int(num_triangles[e]),
            float(belief[e]),
            float(result.errors[e]),
            None if np.isnan(result.errors[e]) else result.averaged[e],
        )
        for e, pair in enumerate(pairs)
    )
    disputed_ids = frozenset(pairs[e].pair_id for e in np.flatnonzero(disputed))
    return GraphDecision(verdicts, result.threshold, _placed(graph, result, bridges), disputed_ids)


def _placed(
    graph: _Graph, result: _Filtered, bridges: np.ndarray
) -> dict[int, tuple[int, np.ndarray]]:
    """GraphDecision.placed: the averaged rotations, by components of the kept pairs that
    are on cycles (not ``bridges``)."""
    cyclic = result.kept & ~bridges
    components = _component_labels(graph.num_nodes, graph.node1[cyclic], graph.node2[cyclic])
    return {
        int(graph.image_ids[node]): (int(components[node]), result.world[node])
        for node in np.flatnonzero(np.isfinite(result.world).all(axis=(1, 2)))
    }


def _decide(
    graph: _Graph, belief: np.ndarray, options: GraphOptions
) -> tuple[_Filtered, np.ndarray]:
    """Averaging and filtering from the believed pairs, and from all pairs where some are
    doubted: the outcome that keeps more pair weight, and (E,) the pairs the other outcome
    decides the other way where it keeps at least ``options.dispute_weight_share`` of that
    weight (GraphDecision.disputed)."""
    doubted = belief < 0.5
    result = _filter_by_averaging(graph, ~doubted, belief, options)
    if not doubted.any():
        return result, np.zeros(graph.num_edges, dtype=bool)
    # Averaging also starts from all pairs, under the same threshold (a mostly wrong start
    # would measure a loose one), and the outcome that keeps more pair weight wins:
    # averaging all pairs is robust to many wrong pairs on its own, and noisy true triangles
    # can doubt enough true pairs around a doppelganger block for the block to win an
    # averaging that starts without them.
    everything = _filter_by_averaging(
        graph, np.ones_like(doubted), belief, options, result.threshold
    )
    weights = [graph.weights[r.kept].sum() for r in (result, everything)]
    winner, runner_up = (result, everything) if weights[0] >= weights[1] else (everything, result)
    near_tie = min(weights) >= options.dispute_weight_share * max(weights)
    return winner, (winner.kept != runner_up.kept) & near_tie


@dataclass(frozen=True)
class _Filtered:
    """Per edge: kept (E,), the rotation the averaged global rotations predict (E, 3, 3) and
    its angle to the edge's own (E,), both NaN where no averaging covered both nodes, and
    whether averaging failed on the edge's component (E,); the error up to which an edge
    agreed; per node, the averaged cam_from_world rotations (N, 3, 3), NaN where none."""

    kept: np.ndarray
    averaged: np.ndarray
    errors: np.ndarray
    unjudged: np.ndarray
    threshold: float
    world: np.ndarray


def _filter_by_averaging(
    graph: _Graph,
    start: np.ndarray,
    belief: np.ndarray,
    options: GraphOptions,
    threshold: float | None = None,
) -> _Filtered:
    """Average rotations over the kept pairs and keep the pairs that agree with them, or that
    no averaging could judge and that are not doubted; then reject the doubted pairs that are
    on no cycle of what is kept (nothing can confirm them). Repeat until nothing changes.

    Args:
        start: (E,) pairs the first averaging uses.
        belief: (E,) each pair's belief (:func:`_beliefs`): below one half it is doubted; at
            ``confirmed_belief`` or more its triangles confirm it, and it agrees up to
            ``max_confirmed_rotation_error_deg``.
        threshold: the rotation error up to which a pair agrees; None measures it on the
            kept pairs of each round (:func:`_rotation_threshold`).
    """
    kept = start
    fixed = threshold
    doubted = belief < 0.5
    confirmed = belief >= options.confirmed_belief
    for _ in range(options.max_iterations):
        averaged, unjudged, world = _averaged_relative_rotations(graph, kept, options)
        with np.errstate(invalid="ignore"):
            errors = _angles_deg(np.swapaxes(graph.rotations, 1, 2) @ averaged)
        threshold = _rotation_threshold(errors[kept], options) if fixed is None else fixed
        unseen = (np.isnan(errors) & ~doubted) | (unjudged & kept)
        # A wide baseline with few inliers can be 10-15 degrees off and still close its
        # triangles; a doppelganger block that closes its own is off by far more.
        limit = np.where(
            confirmed, max(threshold, options.max_confirmed_rotation_error_deg), threshold
        )
        agree = (errors <= limit) | unseen
        # Removing a bridge breaks no cycle, so one pass leaves no new bridges behind.
        updated = agree & ~(doubted & _bridges(graph, agree))
        if np.array_equal(updated, kept):
            break
        kept = updated
    return _Filtered(kept, averaged, errors, unjudged, threshold, world)


def _rotation_threshold(kept_errors: np.ndarray, options: GraphOptions) -> float:
    """The larger of ``max_rotation_error_deg`` and ``rotation_error_scale`` x the median
    error of the kept pairs that averaging measured."""
    measured = kept_errors[np.isfinite(kept_errors)]
    if not len(measured):
        return options.max_rotation_error_deg
    return max(options.max_rotation_error_deg, options.rotation_error_scale * np.median(measured))


def _reasons(result: _Filtered, bridges: np.ndarray) -> list[str]:
    """Reason of each pair's verdict (the module's CONSISTENT ... UNSUPPORTED); ``bridges``:
    the kept pairs on no cycle of kept pairs."""
    disagrees = result.errors > result.threshold
    rejected = np.where(disagrees, ROTATION, UNSUPPORTED)
    judged = np.where(result.unjudged, UNJUDGED, np.where(disagrees, LOOSE, CONSISTENT))
    kept = np.where(bridges, BRIDGE, judged)
    return np.where(result.kept, kept, rejected).tolist()


def _triangles(graph: _Graph, cap: int) -> np.ndarray:
    """(T, 3) edge indices (ab, bc, ac) of the triangles a < b < c, each once; every edge
    contributes at most ``cap`` triangles, those whose weaker other edge is strongest."""
    nodes = np.concatenate([graph.node1, graph.node2])
    others = np.concatenate([graph.node2, graph.node1])
    edges = np.tile(np.arange(graph.num_edges), 2)
    order = np.lexsort((others, nodes))
    starts = np.searchsorted(nodes[order], np.arange(graph.num_nodes + 1))
    neighbours = [others[order[starts[n] : starts[n + 1]]] for n in range(graph.num_nodes)]
    incident = [edges[order[starts[n] : starts[n + 1]]] for n in range(graph.num_nodes)]
    found = []
    for a, b in zip(graph.node1.tolist(), graph.node2.tolist(), strict=True):
        common, in_a, in_b = np.intersect1d(
            neighbours[a], neighbours[b], assume_unique=True, return_indices=True
        )
        if len(common) > cap:
            strength = np.minimum(
                graph.weights[incident[a][in_a]], graph.weights[incident[b][in_b]]
            )
            common = common[np.argpartition(-strength, cap)[:cap]]
        found.append(np.stack([np.full(len(common), a), np.full(len(common), b), common], 1))
    corners = np.sort(np.concatenate(found), axis=1)
    # One int64 key per triangle and per edge: unique and lookup on flat arrays are fast.
    size = np.int64(graph.num_nodes)
    keys = np.unique((corners[:, 0] * size + corners[:, 1]) * size + corners[:, 2])
    corners = np.stack([keys // (size * size), keys // size % size, keys % size], axis=1)
    edge_keys = graph.node1 * size + graph.node2
    by_key = np.argsort(edge_keys)
    columns = [(0, 1), (1, 2), (0, 2)]
    return np.stack(
        [
            by_key[np.searchsorted(edge_keys, corners[:, i] * size + corners[:, j], sorter=by_key)]
            for i, j in columns
        ],
        axis=1,
    )


def _cycle_errors(rotations: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(T,) degrees by which R_ac^T R_bc R_ab misses the identity for triangles (ab, bc, ac)."""
    ab, bc, ac = (rotations[triangles[:, i]] for i in range(3))
    return _angles_deg(np.swapaxes(ac, 1, 2) @ bc @ ab)


def _angles_deg(rotations: np.ndarray) -> np.ndarray:
    """(K,) rotation angles in degrees of (K, 3, 3) rotation matrices."""
    cosine = (np.trace(rotations, axis1=1, axis2=2) - 1) / 2
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def _beliefs(
    graph: _Graph, triangles: np.ndarray, cycle_errors: np.ndarray, options: GraphOptions
) -> np.ndarray:
    """(E,) probability that each edge is right (see the module docstring, step 1).

    Edges are independent binary variables with prior ``prior_right``; a triangle of right
    edges contributes the likelihood ratio r of its cycle error (right against random), any
    other triangle 1. Mean field: an edge's log-odds is its prior's plus, over its triangles,
    log(1 + b1 b2 (r - 1)) with b1, b2 the beliefs in the triangle's other edges; updated
    with damping until the beliefs settle.
    """
    prior = np.full(graph.num_edges, options.prior_right)
    if not len(triangles):
        return prior
    noise_deg = _cycle_noise_deg(cycle_errors, options)
    ratio = _closure_likelihood_ratio(cycle_errors, noise_deg, options)
    log_prior = np.log(prior / (1 - prior))
    belief = prior
    others = ((1, 2), (0, 2), (0, 1))
    for _ in range(_MEAN_FIELD_ROUNDS):
        corner = belief[triangles]
        log_odds = log_prior.copy()
        for column, (i, j) in enumerate(others):
            evidence = np.log1p(corner[:, i] * corner[:, j] * (ratio - 1))
            log_odds += np.bincount(triangles[:, column], evidence, graph.num_edges)
        updated = 1 / (1 + np.exp(-log_odds))
        if np.abs(updated - belief).max() < 1e-6:
            return updated
        belief = (belief + updated) / 2  # damping: plain updates can oscillate
    return belief


# Mean-field rounds at most; beliefs settle in a few dozen on the benchmark graphs.
_MEAN_FIELD_ROUNDS = 200


def _cycle_noise_deg(cycle_errors: np.ndarray, options: GraphOptions) -> float:
    """The Maxwell scale of the triangles of right pairs: ``cycle_noise_deg``, or more where
    the triangles that close better than chance spread wider (rotations from guessed focal
    lengths: a focal 2x off spreads a graph of right pairs over 12-77 degrees).

    Under 45 degrees a random rotation falls 2.5 % of the time, so where a tenth of the
    triangles or more fall there, they are mostly right ones, and their median is 1.54 x the
    scale. Fewer say nothing: a graph of mostly wrong pairs (internet photos of several
    landmarks) would widen the scale until its wrong triangles closed.
    """
    plausible = cycle_errors[cycle_errors < _PLAUSIBLE_CYCLE_ERROR_DEG]
    if len(plausible) < _MIN_PLAUSIBLE_SHARE * len(cycle_errors) or not len(plausible):
        return options.cycle_noise_deg
    return max(options.cycle_noise_deg, float(np.median(plausible)) / _MAXWELL_MEDIAN)


_PLAUSIBLE_CYCLE_ERROR_DEG = 45.0
_MIN_PLAUSIBLE_SHARE = 0.1
_MAXWELL_MEDIAN = 1.538  # median / scale of a Maxwell distribution


def _closure_likelihood_ratio(
    cycle_errors: np.ndarray, noise_deg: float, options: GraphOptions
) -> np.ndarray:
    """(T,) density of each cycle error for a triangle of right pairs over its density for a
    triangle with a wrong pair.

    Right: a Maxwell distribution of scale ``noise_deg``, mixed with ``cycle_outlier_share``
    of random rotations. Wrong: random rotations, (1 - cos t) / pi, mixed with
    ``correlated_wrong_share`` of a Maxwell distribution of scale
    ``correlated_wrong_spread_deg``.
    """
    angle = np.maximum(np.radians(cycle_errors), 1e-6)  # both densities vanish at 0
    outlier, correlated = options.cycle_outlier_share, options.correlated_wrong_share
    right = (1 - outlier) * _maxwell(angle, noise_deg) + outlier * _random_rotation_angle(angle)
    wrong = (1 - correlated) * _random_rotation_angle(angle) + correlated * _maxwell(
        angle, options.correlated_wrong_spread_deg
    )
    return right / wrong


def _maxwell(angle: np.ndarray, scale_deg: float) -> np.ndarray:
    """Density of a rotation angle (radians) whose rotation vector is Gaussian, per axis
    ``scale_deg``."""
    scale = np.radians(scale_deg)
    return np.sqrt(2 / np.pi) * angle**2 * np.exp(-(angle**2) / (2 * scale**2)) / scale**3


def _random_rotation_angle(angle: np.ndarray) -> np.ndarray:
    """Density of the angle (radians) of a uniformly random rotation."""
    return (1 - np.cos(angle)) / np.pi


def _bridges(graph: _Graph, mask: np.ndarray) -> np.ndarray:
    """(E,) edges of ``mask`` whose removal disconnects their component (on no cycle);
    Tarjan's low-link, iterative so that long chains do not hit the recursion limit."""
    adjacency: list[list[tuple[int, int]]] = [[] for _ in range(graph.num_nodes)]
    for edge in np.flatnonzero(mask).tolist():
        a, b = int(graph.node1[edge]), int(graph.node2[edge])
        adjacency[a].append((b, edge))
        adjacency[b].append((a, edge))
    discovered = [-1] * graph.num_nodes
    low = [0] * graph.num_nodes
    bridge = np.zeros(graph.num_edges, dtype=bool)
    clock = 0
    for root in range(graph.num_nodes):
        if discovered[root] >= 0 or not adjacency[root]:
            continue
        discovered[root] = low[root] = clock
        clock += 1
        stack = [(root, -1, 0)]  # (node, edge it was reached by, next adjacency index)
        while stack:
            node, via, index = stack[-1]
            if index < len(adjacency[node]):
                stack[-1] = (node, via, index + 1)
                child, edge = adjacency[node][index]
                if edge == via:
                    continue
                if discovered[child] >= 0:
                    low[node] = min(low[node], discovered[child])
                else:
                    discovered[child] = low[child] = clock
                    clock += 1
                    stack.append((child, edge, 0))
                continue
            stack.pop()
            if stack:
                parent = stack[-1][0]
                low[parent] = min(low[parent], low[node])
                if low[node] > discovered[parent]:
                    bridge[via] = True
    return bridge


def _component_labels(num_nodes: int, node1: np.ndarray, node2: np.ndarray) -> np.ndarray:
    """[num_nodes] connected-component labels 0..C-1 of the graph with edges (node1, node2).

    Each node takes the smallest label among its neighbours' and then its label's label
    (pointer jumping), until nothing changes: a handful of passes on a view graph. Not
    scipy.sparse.csgraph, whose import cost more than the whole stage on a small database
    (docs/performance.md).
    """
    labels = np.arange(num_nodes)
    while True:
        smaller = np.minimum(labels[node1], labels[node2])
        updated = labels.copy()
        np.minimum.at(updated, node1, smaller)
        np.minimum.at(updated, node2, smaller)
        updated = updated[updated]
        if np.array_equal(updated, labels):
            return np.unique(labels, return_inverse=True)[1]
        labels = updated


def _averaged_relative_rotations(
    graph: _Graph, kept: np.ndarray, options: GraphOptions
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average rotations over each component of ``kept`` that has a cycle and predict every
    edge's relative rotation from them.

    Returns:
        (E, 3, 3) cam2_from_cam1 from the averaged rotations (NaN where the edge's nodes are
        not in one averaged component), (E,) whether the edge lies in a component whose
        averaging failed, and the (N, 3, 3) cam_from_world rotations (NaN where none).
    """
    labels = _component_labels(graph.num_nodes, graph.node1[kept], graph.node2[kept])
    global_rotations = np.full((graph.num_nodes, 3, 3), np.nan)
    failed = np.zeros(graph.num_nodes, dtype=bool)
    edges_per_label = np.bincount(labels[graph.node1[kept]], minlength=labels.max() + 1)
    # A tree fits any rotations exactly, so only components with a cycle can contradict a pair.
    for label in np.flatnonzero(edges_per_label >= np.bincount(labels)):
        nodes = np.flatnonzero(labels == label)
        edges = np.flatnonzero(kept & (labels[graph.node1] == label))
        solved = _average_rotations(graph, nodes, edges, options)
        if solved is None:
            failed[nodes] = True
        else:
            global_rotations[nodes] = solved
    first, second = global_rotations[graph.node1], global_rotations[graph.node2]
    same = labels[graph.node1] == labels[graph.node2]
    averaged = np.where(same[:, None, None], second @ np.swapaxes(first, 1, 2), np.nan)
    return averaged, same & failed[graph.node1], global_rotations


def _average_rotations(
    graph: _Graph,
    nodes: np.ndarray,
    edges: np.ndarray,
    options: GraphOptions,
) -> np.ndarray | None:
    """(len(nodes), 3, 3) cam_from_world rotations of one connected component from pycolmap's
    rotation averaging over ``edges``, or None when it fails (its caller limits OpenMP to one
    thread: :func:`reject_inconsistent_pairs`)."""
    reconstruction = pycolmap.Reconstruction()
    # Rotation averaging needs cameras, rigs and frames; their intrinsics play no part.
    camera = pycolmap.Camera(
        camera_id=1, model="SIMPLE_PINHOLE", width=1, height=1, params=[1, 0.5, 0.5]
    )
    reconstruction.add_camera_with_trivial_rig(camera)
    for node in nodes.tolist():
        reconstruction.add_image_with_trivial_frame(
            pycolmap.Image(name=str(node), camera_id=1, image_id=node + 1)
        )
    # num_matches orders the maximum spanning tree that starts the averaging, and it weighs
    # each pair's residual in the L1 and IRLS rounds (pycolmap's INLIER_MATCH_COUNT; GLOMAP
    # weighs all pairs alike). Alike, a doppelganger block of many weak pairs that close their
    # own triangles outvotes the fewer, stronger true pairs it contradicts and turns the
    # averaged world; weighed, a block of few pairs with far more inliers than the true ones
    # can (docs/verification.md). An integer, so weights are scaled to 1..1000.
    tree_weights = np.maximum(1, np.round(1000 * graph.weights / graph.weights.max()))
    pose_graph = pycolmap.PoseGraph()
    for edge in edges.tolist():
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(graph.rotations[edge]), np.zeros(3))
        pose_edge = pycolmap.PoseGraphEdge(pose)
        pose_edge.num_matches = int(tree_weights[edge])
        pose_graph.add_edge(int(graph.node1[edge]) + 1, int(graph.node2[edge]) + 1, pose_edge)
    estimator = pycolmap.RotationEstimatorOptions()
    estimator.random_seed = options.seed
    estimator.max_num_l1_iterations = options.l1_iterations
    estimator.reweighting = pycolmap.RotationAveragingReweighting.INLIER_MATCH_COUNT
    # 0 turns pycolmap's own filter off: it would also drop every image outside the largest
    # component that remains, and the decision here needs the errors of all pairs.
    estimator.max_rotation_error_deg = 0.0
    averaged = pycolmap.run_rotation_averaging(estimator, pose_graph, reconstruction, [])
    if not averaged:
        return None
    images = [reconstruction.image(node + 1) for node in nodes.tolist()]
    if not all(image.has_pose for image in images):
        return None
    return np.array([image.cam_from_world().rotation.matrix() for image in images])


@dataclass(frozen=True)
class ViewGraph:
    """What :func:`read_view_graph` read: the pairs, and the cameras their rotations come
    from (calibrated where calibration ran, else the database's), by camera id."""

    pairs: list[GraphPair]
    cameras: dict[int, pycolmap.Camera]


def read_view_graph(
    database: ColmapDatabase,
    pair_ids: Iterable[int],
    options: GraphOptions | None = None,
    confidences: Mapping[int, float] | None = None,
) -> ViewGraph:
    """The graph's view of verified pairs: their relative rotations, calibrated when
    ``options.calibrate`` is set.

    Calibration runs ``pycolmap.calibrate_view_graph`` on a scratch database in a temporary
    folder that holds only the cameras, the images and the pairs' two-view geometries; the
    user's database is only read. pycolmap estimates the focal length of every camera without
    a prior from all F matrices together (Fetzer et al., WACV 2020) and turns each F it can
    explain into an essential matrix (CALIBRATED); ``pycolmap.estimate_two_view_geometry_pose``
    then decomposes it on the pair's inliers, as COLMAP's global mapper does; a pair whose F
    pycolmap finds inconsistent with the calibrated focal lengths (DEGENERATE) is posed from
    its stored model with the calibrated cameras all the same, which is far closer to the truth
    than the guessed focal's pose (a mix of both biases the averaged rotations: see
    docs/verification.md). Its own pose re-estimation (a RANSAC per pair) is off: 20x slower
    for the same rotations. A pair whose pose fails keeps its stored rotation with
    ``calibrated=False``.

    F determines the focal length only where the optical axes do not all meet in one point.
    Where they do (a turntable, an orbit aimed at one spot, ``pycolmap.synthesize_dataset``),
    pycolmap keeps about the guess and reports most pairs as calibrated all the same.

    Args:
        database: the open database (read only).
        pair_ids: pairs to read; those without a stored geometry with inliers, or that cannot
            be posed, are left out (the graph cannot judge them).
        options: the stage's options (defaults: GraphOptions()).
        confidences: optional ``GraphPair.confidence`` by pair id (default 1).

    Returns:
        The pairs in ascending pair id order, and the cameras.
    """
    options = options or GraphOptions()
    stored = _stored_geometries(database, pair_ids)
    guessed = ViewGraph(_graph_pairs(stored, {}, confidences or {}), database.cameras())
    if not (options.calibrate and stored):
        return guessed
    rotations, cameras = _calibrated_rotations(database, stored, options)
    calibrated = ViewGraph(_graph_pairs(stored, rotations, confidences or {}), cameras)
    # Calibration from few F matrices per camera (one camera per internet photo) can fail,
    # and then the database's guess gives the better rotations. True triangles close near 0
    # and random ones near 120 degrees, so a low quantile measures the true ones while a
    # quarter of them are true. Both hold the same pairs with the same inlier counts, so they
    # share their triangles.
    triangles = _triangles(_Graph.from_pairs(guessed.pairs), options.max_triangles_per_pair)
    guessed_error, calibrated_error = (
        _closure_error(g.pairs, triangles) for g in (guessed, calibrated)
    )
    # A guess that is the same for every photo can close triangles as well as the truth while
    # it biases every rotation, so calibrated rotations whose triangles close within the
    # rotation threshold are kept unless the guess closes far better. Where neither closes
    # (focal lengths that F cannot determine: an orbit aimed at one point), the better wins.
    usable = calibrated_error <= options.max_rotation_error_deg and calibrated_error <= (
        options.max_calibrated_closure_ratio * guessed_error
    )
    no_worse = not calibrated_error > guessed_error  # also without triangles (NaN)
    return calibrated if usable or no_worse else guessed


def _graph_pairs(
    stored: Mapping[int, pycolmap.TwoViewGeometry],
    calibrated: Mapping[int, np.ndarray],
    confidences: Mapping[int, float],
) -> list[GraphPair]:
    """GraphPairs in ascending pair id order, with the calibrated rotation where there is one
    and the stored one elsewhere."""
    pairs = []
    for pair_id in sorted(stored):
        rotation = calibrated.get(pair_id, stored[pair_id].cam2_from_cam1.rotation.matrix())
        pairs.append(
            GraphPair(
                pair_id,
                *pycolmap.pair_id_to_image_pair(pair_id),
                rotation,
                len(stored[pair_id].inlier_matches),
                confidences.get(pair_id, 1.0),
                calibrated=pair_id in calibrated,
            )
        )
    return pairs


def _closure_error(pairs: Sequence[GraphPair], triangles: np.ndarray) -> float:
    """The 25th percentile of the cycle errors in degrees of ``triangles`` (edge indices into
    ``pairs``); NaN without one (:func:`read_view_graph` then keeps the calibrated cameras)."""
    if not len(triangles):
        return float("nan")
    rotations = np.array([pair.rotation for pair in pairs])
    return float(np.percentile(_cycle_errors(rotations, triangles), 25))


def _stored_geometries(
    database: ColmapDatabase, pair_ids: Iterable[int]
) -> dict[int, pycolmap.TwoViewGeometry]:
    """Stored geometries with inliers, by pair id, each with a relative pose: COLMAP's own
    verification stores none for uncalibrated pairs, so those are posed here with the
    database's cameras; a pair that cannot be posed is left out (the graph cannot judge it)."""
    stored = {}
    for pair_id in set(pair_ids):
        image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
        geometry = database.geometry(image_id1, image_id2)
        if geometry is None or len(geometry.inlier_matches) == 0:
            continue
        if geometry.cam2_from_cam1 is None and not pycolmap.estimate_two_view_geometry_pose(
            database.camera_of(image_id1),
            database.keypoints(image_id1),
            database.camera_of(image_id2),
            database.keypoints(image_id2),
            geometry,  # a copy read from the database: posing it writes nothing back
        ):
            continue
        stored[pair_id] = geometry
    return stored


def _calibrated_rotations(
    database: ColmapDatabase,
    geometries: Mapping[int, pycolmap.TwoViewGeometry],
    options: GraphOptions,
) -> tuple[dict[int, np.ndarray], dict[int, pycolmap.Camera]]:
    """cam2_from_cam1 rotations by pair id of the pairs posed with calibrated cameras, and
    the cameras (the database's where calibration failed or too few pairs constrain it:
    ``options.min_calibration_pairs``); calibration starts from ``options.calibration_start``
    x the focal length of each camera without a prior one."""
    calibration = pycolmap.ViewGraphCalibrationOptions()
    calibration.reestimate_relative_pose = False
    with tempfile.TemporaryDirectory(prefix="scnet-graph-") as folder:
        path = Path(folder) / "calibration.db"
        _write_scratch_database(database, geometries, path, options.calibration_start)
        if not pycolmap.calibrate_view_graph(path, calibration):
            return {}, database.cameras()
        with pycolmap.Database.open(path) as scratch:
            calibrated = {camera.camera_id: camera for camera in scratch.read_all_cameras()}
            pair_ids, results = scratch.read_two_view_geometries()
    images = database.images()
    cameras = _constrained(calibrated, geometries, images, options.min_calibration_pairs)
    chosen = {**database.cameras(), **cameras}
    rotations = {}
    for pair_id, result in zip(pair_ids, results, strict=True):
        image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
        camera_ids = (images[image_id1].camera_id, images[image_id2].camera_id)
        # DEGENERATE where F disagrees with the calibrated focal lengths (wide baselines, a
        # plane): its stored model, posed with the calibrated cameras, is still far closer to
        # the truth than the pose of the guessed focal. The scratch geometry holds that pose.
        # So does a pair with a camera that kept the database's focal length.
        usable = result.config == _CALIBRATED and all(c in cameras for c in camera_ids)
        geometry = result if usable else geometries[pair_id]
        if pycolmap.estimate_two_view_geometry_pose(
            chosen[camera_ids[0]],
            database.keypoints(image_id1),
            chosen[camera_ids[1]],
            database.keypoints(image_id2),
            geometry,
        ):
            rotations[pair_id] = geometry.cam2_from_cam1.rotation.matrix()
    return rotations, chosen


def _constrained(
    calibrated: Mapping[int, pycolmap.Camera],
    geometries: Mapping[int, pycolmap.TwoViewGeometry],
    images: Mapping[int, pycolmap.Image],
    min_pairs: int,
) -> dict[int, pycolmap.Camera]:
    """The calibrated cameras, by camera id, that are in at least ``min_pairs`` of the pairs."""
    support = Counter(
        camera_id
        for pair_id in geometries
        for camera_id in {images[i].camera_id for i in pycolmap.pair_id_to_image_pair(pair_id)}
    )
    return {
        camera_id: camera
        for camera_id, camera in calibrated.items()
        if support[camera_id] >= min_pairs
    }


def _write_scratch_database(
    database: ColmapDatabase,
    geometries: Mapping[int, pycolmap.TwoViewGeometry],
    path: Path,
    start: float,
) -> None:
    """What calibrate_view_graph reads without pose re-estimation: cameras (focal lengths
    without a prior scaled by ``start``) and images (ids kept) and the pairs' stored
    geometries."""
    image_pairs = {pair_id: pycolmap.pair_id_to_image_pair(pair_id) for pair_id in geometries}
    image_ids = sorted({image_id for pair in image_pairs.values() for image_id in pair})
    images = database.images()
    with pycolmap.Database.open(path) as scratch, pycolmap.DatabaseTransaction(scratch):
        for camera_id in sorted({images[image_id].camera_id for image_id in image_ids}):
            camera = copy.deepcopy(database.cameras()[camera_id])
            if not camera.has_prior_focal_length:
                camera.params[camera.focal_length_idxs()] *= start
            scratch.write_camera(camera, use_camera_id=True)
        for image_id in image_ids:
            image = images[image_id]
            scratch.write_image(
                pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image_id),
                use_image_id=True,
            )
        for pair_id, geometry in geometries.items():
            scratch.write_two_view_geometry(*image_pairs[pair_id], geometry)


# --------------------------------------------------------------------------- a true minority

# Samples of the two-point search for a translation under a known rotation: a clean pair of
# matches among 10 % inliers is drawn with probability 0.01, so 2,000 draws miss it 2e-9 times.
_TRANSLATION_SAMPLES = 2000
_PRESCORED_MATCHES = 256  # matches every candidate translation is first scored on
_FULLY_SCORED = 32  # candidates with the best such scores, then scored on every match
_REFINED_MATCHES = 256  # agreeing matches a pose is refined on, at most


def keep_agreeing_pairs(
    database: ColmapDatabase,
    graph: ViewGraph,
    decision: GraphDecision,
    geometry: GeometryOptions,
    min_share: float,
    re_verified: Collection[int] = (),
) -> GraphDecision:
    """The decision with the rejected pairs kept whose own inliers fit the averaged rotations;
    pairs in ``re_verified`` (:func:`reverify_rejected` gave them a geometry whose pose agrees
    with the graph, which is better than their own) keep their verdict.

    A pair is rejected when its relative rotation disagrees with the graph's. Where the pair's
    matches are right but its pose is not (little parallax, most matches on one plane: an F or
    H that several motions explain), at least ``min_share`` of its inliers still fit the
    rotation the graph predicts for one translation, in the calibrated cameras, while the
    inliers of a wrong pair fit it no better than chance allows. Such a pair keeps its
    geometry (``AGREEING``); the mappers estimate poses of their own from its inliers.
    """
    verdicts = []
    for verdict in decision.verdicts:
        judged = verdict.averaged_rotation is not None and verdict.pair_id not in re_verified
        if not verdict.kept and judged:
            share = _inlier_share_agreeing(database, graph, verdict, geometry)
            if share >= min_share:
                verdict = replace(verdict, kept=True, reason=AGREEING)
        verdicts.append(verdict)
    return replace(decision, verdicts=tuple(verdicts))


def _inlier_share_agreeing(
    database: ColmapDatabase, graph: ViewGraph, verdict: GraphVerdict, geometry: GeometryOptions
) -> float:
    image_id1, image_id2 = pycolmap.pair_id_to_image_pair(verdict.pair_id)
    inliers = database.geometry(image_id1, image_id2).inlier_matches
    rays1, rays2, threshold = _matched_rays(database, graph, verdict.pair_id, inliers, geometry)
    return float(_agreeing_with_rotation(rays1, rays2, verdict.averaged_rotation, threshold).mean())


def reverify_rejected(
    database: ColmapDatabase,
    graph: ViewGraph,
    decision: GraphDecision,
    geometry: GeometryOptions,
    max_chance_probability: float,
) -> dict[int, pycolmap.TwoViewGeometry]:
    """New geometries for rejected pairs whose matches hold a true minority, and for loose
    pairs (kept, off the averaged rotations) whose matches give one closer to the graph.

    A pair the graph rejects may still overlap: its pairwise model (a doppelganger's, or a
    wrong model of a wide baseline) just outvoted the true one. Each is estimated again from
    the matches that agree with the rotation the graph predicts for it
    (:func:`_graph_guided_geometry`); a loose pair's new pose must also be closer to the graph
    than its own.

    Returns:
        The new geometry by pair id, for the pairs that have one.
    """
    found = {}
    for verdict in decision.verdicts:
        revisable = not verdict.kept or verdict.reason == LOOSE
        if not revisable or verdict.averaged_rotation is None:
            continue
        bound = min(decision.max_rotation_error_deg, verdict.rotation_error_deg)
        candidate = _graph_guided_geometry(
            database,
            graph,
            verdict.pair_id,
            verdict.averaged_rotation,
            bound,
            geometry,
            max_chance_probability,
        )
        if candidate is not None:
            found[verdict.pair_id] = candidate
    return found


def recover_unverified(
    database: ColmapDatabase,
    graph: ViewGraph,
    decision: GraphDecision,
    pair_ids: Iterable[int],
    geometry: GeometryOptions,
    max_chance_probability: float,
) -> dict[int, pycolmap.TwoViewGeometry]:
    """Geometries for pairs that pairwise verification rejected and that the graph explains.

    A wide baseline with a few percent of true matches among thousands fails the pairwise
    test: its RANSAC finds the outliers' model, or none (Strecha fountain-P11's 0-9 and 1-10
    with mutual nearest neighbours). Where the averaged rotations place both of its images,
    the rotation between them is known, and the raw matches that agree with it for one
    translation are mostly the true ones; pycolmap estimates them as for a rejected pair
    (:func:`_graph_guided_geometry`).

    Args:
        pair_ids: the pairs to try, e.g. those pairwise verification decided without a
            verified geometry. Only pairs whose two images the averaging placed in one
            component of pairs on cycles (``GraphDecision.placed``) and that a kept pair of
            each joins to one third image are tried: across a bridge the rotation rests on
            one pair that nothing confirms, and a pair with such a third image closes a
            triangle of kept pairs, which is where a missed overlap lies (every pair
            recovered on the development scenes has one). Trying every placed pair was most
            of the stage's time in a database of several scenes that wrong bridges joined.

    Returns:
        The new geometry by pair id, for the pairs that have one.
    """
    neighbours: dict[int, set[int]] = {}
    for verdict in decision.verdicts:
        if verdict.kept:
            image_id1, image_id2 = pycolmap.pair_id_to_image_pair(verdict.pair_id)
            neighbours.setdefault(image_id1, set()).add(image_id2)
            neighbours.setdefault(image_id2, set()).add(image_id1)
    found = {}
    for pair_id in pair_ids:
        image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
        predicted = decision.predicted_rotation(image_id1, image_id2)
        shared = neighbours.get(image_id1, set()) & neighbours.get(image_id2, set())
        if predicted is None or not shared:
            continue
        candidate = _graph_guided_geometry(
            database,
            graph,
            pair_id,
            predicted,
            decision.max_rotation_error_deg,
            geometry,
            max_chance_probability,
        )
        if candidate is not None:
            found[pair_id] = candidate
    return found


def with_recovered(decision: GraphDecision, pair_ids: Iterable[int]) -> GraphDecision:
    """The decision with a ``recovered`` verdict appended for each of ``pair_ids``
    (:func:`recover_unverified`'s), so that a summary or a view of the graph shows them."""
    added = tuple(
        GraphVerdict(
            pair_id,
            True,
            RECOVERED,
            0,
            float("nan"),
            float("nan"),
            decision.predicted_rotation(*pycolmap.pair_id_to_image_pair(pair_id)),
        )
        for pair_id in pair_ids
    )
    return replace(decision, verdicts=decision.verdicts + added)


def _graph_guided_geometry(
    database: ColmapDatabase,
    graph: ViewGraph,
    pair_id: int,
    predicted: np.ndarray,
    max_error_deg: float,
    geometry: GeometryOptions,
    max_chance_probability: float,
) -> pycolmap.TwoViewGeometry | None:
    """pycolmap's geometry of the raw matches that agree with the ``predicted``
    cam2_from_cam1 rotation for some translation (a two-point search, in the graph's
    cameras), when it passes the pairwise tests (inlier floor, chance test) and a pose within
    ``max_error_deg`` of the predicted rotation explains it: its own, or else the pose refined
    from the predicted rotation, where that explains at least as many of the agreeing matches
    as the geometry's inliers; else None."""
    image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
    matches = _raw_matches(database, pair_id)
    rays1, rays2, threshold = _matched_rays(database, graph, pair_id, matches, geometry)
    agree = _agreeing_with_rotation(rays1, rays2, predicted, threshold)
    cameras = _cameras_of(database, graph.cameras, image_id1, image_id2)
    # The estimate's inliers are some of the agreeing matches. Where random matches fill an
    # epipolar band as easily as these agree, estimating them is futile, and pycolmap's
    # estimate was most of the recovery's time on real matches (docs/verification.md).
    agreeing = pycolmap.TwoViewGeometry()
    agreeing.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
    agreeing.inlier_matches = matches[agree]
    futile = explained_by_chance(
        agreeing, len(matches), *cameras, geometry.max_error_px, max_chance_probability
    )
    if agree.sum() < geometry.min_num_inliers or futile:
        return None
    database_cameras = database.cameras()
    images = database.images()
    camera1 = database_cameras[images[image_id1].camera_id]
    camera2 = database_cameras[images[image_id2].camera_id]
    candidate = estimate_geometry(
        camera1,
        database.keypoints(image_id1),
        camera2,
        database.keypoints(image_id2),
        matches[agree],
        geometry,
    )
    if not is_verified(candidate, geometry):
        return None
    chance = explained_by_chance(
        candidate, len(matches), *cameras, geometry.max_error_px, max_chance_probability
    )
    rotation = _calibrated_rotation(database, graph.cameras, image_id1, image_id2, candidate)
    if chance or rotation is None:
        return None
    if _angles_deg((rotation.T @ predicted)[None])[0] <= max_error_deg:
        return candidate
    # A few dozen matches of a wide baseline often fit a second pose about as well as the
    # true one, and pycolmap's RANSAC then returns either (docs/verification.md). The graph
    # breaks the tie where the pose refined from its rotation stays within the bound and
    # explains at least as many of these matches as pycolmap's model.
    refined = _refined_pose(cameras, rays1[agree], rays2[agree], predicted, threshold)
    if refined is None:
        return None
    rotation, explained = refined
    close = _angles_deg((rotation.T @ predicted)[None])[0] <= max_error_deg
    return candidate if close and explained >= len(candidate.inlier_matches) else None


def _refined_pose(
    cameras: tuple[pycolmap.Camera, pycolmap.Camera],
    rays1: np.ndarray,
    rays2: np.ndarray,
    predicted: np.ndarray,
    threshold: float,
) -> tuple[np.ndarray, int] | None:
    """The cam2_from_cam1 rotation that ``pycolmap.refine_relative_pose`` (tangent Sampson
    error) reaches from the ``predicted`` rotation and the translation that best fits it, on
    matched rays (M, 3) that agree with it, and how many of them the refined pose explains
    within ``threshold``; None where the refinement fails. A pair of many agreeing matches is
    refined on a seeded sample of them: its pose is fixed long before, and refining every
    one of them was most of the tie-break's time (docs/performance.md)."""
    sample = np.arange(len(rays1))
    if len(sample) > _REFINED_MATCHES:
        sample = np.random.default_rng(0).choice(len(sample), _REFINED_MATCHES, replace=False)
    # t . ((R x1) x x2) = 0 for every agreeing match: t is the normals' null direction.
    normals = np.cross(rays1[sample] @ predicted.T, rays2[sample])
    translation = np.linalg.svd(normals)[2][-1]
    start = pycolmap.Rigid3d(pycolmap.Rotation3d(predicted), translation)
    pixels = [
        camera.img_from_cam(rays[sample])
        for camera, rays in zip(cameras, (rays1, rays2), strict=True)
    ]
    refined = pycolmap.refine_relative_pose(
        start, cameras[0], pixels[0], cameras[1], pixels[1], np.ones(len(sample), dtype=bool)
    )
    if refined is None:
        return None
    pose = refined["cam2_from_cam1"]
    rotation = pose.rotation.matrix()
    direction = pose.translation / np.linalg.norm(pose.translation)
    rotated = rays1 @ rotation.T
    normals, forms = np.cross(rotated, rays2), _sampson_forms(rotation, rotated, rays2)
    explained = _within(direction[None], normals, forms, threshold * threshold)
    return rotation, int(explained.sum())


def _matched_rays(
    database: ColmapDatabase,
    graph: ViewGraph,
    pair_id: int,
    matches: np.ndarray,
    geometry: GeometryOptions,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Rays (M, 3) of both images' matched keypoints in the graph's cameras, and the pixel
    threshold in normalized units, through the smaller focal length (the stricter)."""
    image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
    camera1, camera2 = _cameras_of(database, graph.cameras, image_id1, image_id2)
    rays1 = _rays(camera1, database.keypoints(image_id1)[matches[:, 0]])
    rays2 = _rays(camera2, database.keypoints(image_id2)[matches[:, 1]])
    focal = min(camera1.mean_focal_length(), camera2.mean_focal_length())
    return rays1, rays2, geometry.max_error_px / focal


def _agreeing_with_rotation(
    rays1: np.ndarray, rays2: np.ndarray, rotation: np.ndarray, threshold: float
) -> np.ndarray:
    """(M,) bool: the largest set of matches that one translation t explains under the fixed
    ``rotation`` (x2^T [t]x R x1 = 0, Sampson distance below ``threshold`` in normalized
    units). Two matches fix t = a_i x a_j with a_k = (R x1_k) x x2_k; rays (M, 3) with z = 1;
    non-finite rays never agree."""
    finite = np.isfinite(rays1).all(axis=1) & np.isfinite(rays2).all(axis=1)
    best = np.zeros(len(rays1), dtype=bool)
    usable = np.flatnonzero(finite)
    if len(usable) < 2:
        return best
    rotated = rays1 @ rotation.T
    normals = np.cross(rotated, rays2)  # (M, 3): t . normal_k = 0 for an inlier
    forms = _sampson_forms(rotation, rotated, rays2)
    squared = threshold * threshold
    rng = np.random.default_rng(0)
    samples = rng.choice(usable, size=(_TRANSLATION_SAMPLES, 2))
    translations = np.cross(normals[samples[:, 0]], normals[samples[:, 1]])
    norms = np.linalg.norm(translations, axis=1)
    translations = translations[norms > 1e-12] / norms[norms > 1e-12, None]
    if not len(translations):
        return best
    # Scoring every candidate on every match cost most of the stage on real matches
    # (docs/performance.md). Score them on a random subset first, then only the most promising
    # on every match: the right translation explains its share of the subset and stays among
    # them.
    subset = rng.choice(usable, size=min(len(usable), _PRESCORED_MATCHES), replace=False)
    prescores = _within(translations, normals[subset], forms[subset], squared).sum(axis=0)
    promising = translations[np.argsort(-prescores, kind="stable")[:_FULLY_SCORED]]
    explained = _within(promising, normals, forms, squared)  # (M, candidates)
    counts = explained.sum(axis=0)
    if counts.max() == 0:
        return best
    return finite & explained[:, np.argmax(counts)]  # the first of the largest sets


def _within(
    translations: np.ndarray, normals: np.ndarray, forms: np.ndarray, squared: float
) -> np.ndarray:
    """(M, T) whether each match's squared Sampson distance to E = [t]x R, for each of the
    (T, 3) ``translations``, is below ``squared``: (t . normal)^2 < squared t^T S t, with the
    (M, 3) ``normals`` and the (M, 6) quadratic ``forms`` of :func:`_sampson_forms` (the
    distance's denominator multiplied out: a division over every candidate and match was
    most of the search's time). Two matrix products score every candidate at once, where
    elementwise terms per candidate dominated the stage (docs/performance.md)."""
    tx, ty, tz = translations.T
    monomials = np.stack([tx * tx, ty * ty, tz * tz, 2 * tx * ty, 2 * tx * tz, 2 * ty * tz])
    residuals = normals @ translations.T
    residuals *= residuals
    return residuals < squared * (forms @ monomials)


def _sampson_forms(rotation: np.ndarray, rotated: np.ndarray, rays2: np.ndarray) -> np.ndarray:
    """(M, 6) entries 00, 11, 22, 01, 02, 12 of S = sum_i u_i u_i^T per match, where t . u_i
    are the first two components of E x1 = t x (R x1) and of E^T x2 = R^T (x2 x t) (whose j-th
    component is t . (R[:, j] x x2)): the squared denominator of the Sampson distance is
    t^T S t."""
    rx, ry, rz = rotated.T
    zeros = np.zeros_like(rx)
    directions = np.stack(
        [
            np.stack([zeros, rz, -ry], axis=1),
            np.stack([-rz, zeros, rx], axis=1),
            np.cross(rotation[:, 0], rays2),
            np.cross(rotation[:, 1], rays2),
        ],
        axis=1,
    )  # (M, 4, 3)
    forms = np.einsum("mia,mib->mab", directions, directions)
    return forms[:, [0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]]


def _raw_matches(database: ColmapDatabase, pair_id: int) -> np.ndarray:
    (pair,) = database.iter_pairs([pair_id])
    return pair.matches


def _rays(camera: pycolmap.Camera, points: np.ndarray) -> np.ndarray:
    """(N, 3) camera rays (z = 1) of pixel points; NaN where undistortion fails."""
    normalized = np.asarray(camera.cam_from_img(points), dtype=np.float64).reshape(-1, 2)
    return np.c_[normalized, np.ones(len(normalized))]


def _cameras_of(database, cameras, image_id1: int, image_id2: int):
    images = database.images()
    return cameras[images[image_id1].camera_id], cameras[images[image_id2].camera_id]


def _calibrated_rotation(database, cameras, image_id1, image_id2, geometry) -> np.ndarray | None:
    """The geometry's cam2_from_cam1 rotation posed with the graph's cameras, or None."""
    posed = copy.deepcopy(geometry)  # posing writes cam2_from_cam1
    camera1, camera2 = _cameras_of(database, cameras, image_id1, image_id2)
    if not pycolmap.estimate_two_view_geometry_pose(
        camera1, database.keypoints(image_id1), camera2, database.keypoints(image_id2), posed
    ):
        return None
    return posed.cam2_from_cam1.rotation.matrix()

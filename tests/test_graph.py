"""The view-graph stage: synthetic view graphs with planted wrong pairs, its scale, and the
calibration that makes rotations from guessed focal lengths fit to judge."""

from __future__ import annotations

import importlib
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from scnet_sfm.colmap import ColmapDatabase
from scnet_sfm.epipolar import sampson_error
from scnet_sfm.errors import ConfigError, GeometryError
from scnet_sfm.two_view import GeometryOptions, estimate_geometry
from scnet_sfm.verify.graph import (
    AGREEING,
    BRIDGE,
    CONSISTENT,
    LOOSE,
    ROTATION,
    GraphDecision,
    GraphOptions,
    GraphPair,
    GraphVerdict,
    _refined_pose,
    _sampson_forms,
    _within,
    keep_agreeing_pairs,
    read_view_graph,
    reject_inconsistent_pairs,
)


def about_z(degrees: float) -> np.ndarray:
    return Rotation.from_euler("z", degrees, degrees=True).as_matrix()


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()


def perturbed(rotation: np.ndarray, noise_deg: float, rng: np.random.Generator) -> np.ndarray:
    """``rotation`` after a random rotation of about ``noise_deg`` per axis."""
    return Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg), 3)).as_matrix() @ rotation


def rotation_angle_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1))))


@dataclass
class LabelledGraph:
    """Pairs and what each truly is: true, bridge (true, on no cycle), doppelganger, random,
    cross (between two landmarks)."""

    pairs: list[GraphPair]
    labels: dict[int, str]

    def add(self, image_id1: int, image_id2: int, rotation: np.ndarray, label: str, inliers=200):
        """Add cam2_from_cam1 ``rotation`` of (image_id1, image_id2) in either id order."""
        if image_id1 > image_id2:
            image_id1, image_id2, rotation = image_id2, image_id1, rotation.T
        pair_id = pycolmap.image_pair_to_pair_id(image_id1, image_id2)
        if pair_id not in self.labels:
            self.labels[pair_id] = label
            self.pairs.append(GraphPair(pair_id, image_id1, image_id2, rotation, int(inliers)))

    def outcome(self, options: GraphOptions | None = None) -> tuple[Counter, dict]:
        """(label, kept) counts and the verdicts by pair id."""
        decision = reject_inconsistent_pairs(self.pairs, options)
        counts = Counter((self.labels[v.pair_id], v.kept) for v in decision.verdicts)
        return counts, {v.pair_id: v for v in decision.verdicts}


RING_AZIMUTHS = np.arange(40) * 9.0  # of the ring's images 1-40, by index 0-39


def azimuth_gap(i: int, j: int) -> float:
    """Degrees of azimuth between ring images of indices i and j."""
    return abs((RING_AZIMUTHS[j] - RING_AZIMUTHS[i] + 180) % 360 - 180)


def true_ring(rng: np.random.Generator, noise_deg: float):
    """Images 1-40 on a circle around a building, all looking at it, and their true pairs
    (images within 40 degrees of azimuth: 170 pairs); also the world-to-camera rotations, by
    index 0-39."""
    # Camera axes: x along the circle, y down, z towards the building (world z up).
    facing = np.array([[0.0, 1, 0], [0, 0, -1], [-1, 0, 0]])
    world_to_camera = [perturbed(facing @ about_z(-a), 3, rng) for a in RING_AZIMUTHS]
    graph = LabelledGraph([], {})
    for i in range(40):
        for j in range(i + 1, 40):
            if azimuth_gap(i, j) <= 40:
                relative = perturbed(world_to_camera[j] @ world_to_camera[i].T, noise_deg, rng)
                graph.add(i + 1, j + 1, relative, "true", rng.integers(100, 400))
    return graph, world_to_camera


def add_block(
    graph,
    world_to_camera,
    rng,
    images: int,
    gap: tuple[float, float],
    turn_deg: float,
    noise_deg: float,
    inliers,
) -> None:
    """Doppelganger pairs: ring images 1..``images`` matched to those ``gap`` degrees of
    azimuth further on as if the building were turned by ``turn_deg``; ``inliers()`` gives
    each pair's count."""
    turn = about_z(turn_deg)
    for i in range(images):
        for j in range(40):
            if gap[0] <= (RING_AZIMUTHS[j] - RING_AZIMUTHS[i]) % 360 <= gap[1]:
                fake = perturbed(world_to_camera[j] @ turn @ world_to_camera[i].T, noise_deg, rng)
                graph.add(i + 1, j + 1, fake, "doppelganger", inliers())


def ring_scene(seed: int, noise_deg: float = 1.0) -> LabelledGraph:
    """Images 1-40 on a circle around a building with four equal facades, all looking at it.

    - true pairs: images within 40 degrees of azimuth (about 4 on each side), 170 pairs;
    - doppelganger block: images 1-5 matched to those 80-100 degrees further on as if the
      building were turned by 90 degrees (15 pairs, as many inliers as true pairs). They agree
      with each other, so every triangle through them closes; only the loop around the
      building contradicts them, and a fold that suited them would have to break about 20
      true pairs of the ring;
    - 15 pairs of far-apart images with random rotations (unrelated photos);
    - a second landmark, images 111-115, tied to image 4 by 2 random pairs;
    - bridges: image 101 seen only with image 2, and a chain 102-103 hanging off image 7.
    """
    rng = np.random.default_rng(seed)
    graph, world_to_camera = true_ring(rng, noise_deg)
    add_block(
        graph, world_to_camera, rng, 5, (80, 100), 90, noise_deg, lambda: rng.integers(100, 400)
    )
    while sum(label == "random" for label in graph.labels.values()) < 15:
        i, j = rng.choice(40, 2, replace=False)
        if azimuth_gap(i, j) > 40:
            graph.add(i + 1, j + 1, random_rotation(rng), "random", rng.integers(30, 200))
    for image_id1, image_id2 in ((2, 101), (7, 102), (102, 103)):
        graph.add(image_id1, image_id2, random_rotation(rng), "bridge")
    landmark = [random_rotation(rng) for _ in range(5)]
    for a in range(5):
        for b in range(a + 1, 5):
            relative = perturbed(landmark[b] @ landmark[a].T, noise_deg, rng)
            graph.add(111 + a, 111 + b, relative, "true")
    graph.add(4, 111, random_rotation(rng), "cross")
    graph.add(4, 112, random_rotation(rng), "cross")
    return graph


@pytest.mark.parametrize(("seed", "noise_deg"), [(0, 1.0), (1, 1.0), (2, 1.0), (3, 2.0)])
def test_planted_wrong_pairs_are_cut_and_true_pairs_kept(seed: int, noise_deg: float) -> None:
    graph = ring_scene(seed, noise_deg)
    counts, verdicts = graph.outcome()
    total = Counter(graph.labels.values())
    assert counts["random", False] == total["random"] == 15
    assert counts["cross", False] == total["cross"] == 2
    assert counts["doppelganger", False] >= 0.9 * total["doppelganger"]
    assert counts["true", True] >= 0.99 * total["true"]
    bridges = [v for pair_id, v in verdicts.items() if graph.labels[pair_id] == "bridge"]
    assert [(v.kept, v.reason) for v in bridges] == [(True, BRIDGE)] * 3


def test_a_doppelganger_block_closes_its_triangles_and_averaging_finds_it() -> None:
    graph = ring_scene(0)
    _, verdicts = graph.outcome()
    block = [v for pair_id, v in verdicts.items() if graph.labels[pair_id] == "doppelganger"]
    # The block closes its own triangles, so the beliefs trust it: the loop around the
    # building finds it, through averaging.
    assert np.median([v.belief for v in block]) > 0.99
    assert all(not v.kept and v.reason == ROTATION for v in block)
    assert all(80 < v.rotation_error_deg < 100 for v in block)


@pytest.mark.parametrize("block_images", [8, 16])
def test_a_block_of_many_weak_pairs_does_not_turn_the_world(block_images: int) -> None:
    """A front and back with the same face: the first images of the ring matched to the ones
    opposite as if the building were turned by 180 degrees, 3 pairs each with 30 inliers (the
    true pairs have 100-400). Averaging that weighed all pairs alike kept the whole block (24 and
    48 pairs) and cut 20 true pairs of the ring instead."""
    rng = np.random.default_rng(0)
    graph, world_to_camera = true_ring(rng, noise_deg=1.0)
    add_block(graph, world_to_camera, rng, block_images, (170, 190), 180, 1.0, lambda: 30)
    counts, _ = graph.outcome()
    total = Counter(graph.labels.values())
    assert total["doppelganger"] == 3 * block_images
    assert counts == {("true", True): total["true"], ("doppelganger", False): 3 * block_images}


def heavy_block_ring(seed: int) -> LabelledGraph:
    """The ring with a block nearly as heavy as the true pairs it contradicts: images 1-6
    matched, 250 inliers a pair, to those opposite as if the building were turned by 180
    degrees (its front and back alike), and 15 random pairs between far-apart images
    (unrelated photos), which the beliefs doubt, so averaging also starts from all pairs."""
    rng = np.random.default_rng(seed)
    graph, world_to_camera = true_ring(rng, noise_deg=1.0)
    add_block(graph, world_to_camera, rng, 6, (170, 190), 180, 1.0, lambda: 250)
    while sum(label == "random" for label in graph.labels.values()) < 15:
        i, j = rng.choice(40, 2, replace=False)
        if azimuth_gap(i, j) > 40:
            graph.add(i + 1, j + 1, random_rotation(rng), "random", rng.integers(30, 200))
    return graph


def test_two_near_equal_explanations_are_reported_as_disputed() -> None:
    graph = heavy_block_ring(seed=0)
    decision = reject_inconsistent_pairs(graph.pairs)
    counts = Counter((graph.labels[v.pair_id], v.kept) for v in decision.verdicts)
    assert counts == {("true", True): 160, ("doppelganger", False): 18, ("random", False): 15}
    # The true world wins, by little: the other outcome keeps the whole block and cuts 20
    # true pairs of the ring for it. Those 38 pairs are the dispute.
    disputed = Counter(graph.labels[p] for p in decision.disputed)
    assert disputed == {"doppelganger": 18, "true": 20}
    assert decision.disputed_image_ids == {
        i for p in decision.disputed for i in pycolmap.pair_id_to_image_pair(p)
    }
    # Only a near tie is a dispute; and a block that clearly loses is none.
    strict = reject_inconsistent_pairs(graph.pairs, GraphOptions(dispute_weight_share=0.999))
    assert strict.disputed == frozenset()
    assert reject_inconsistent_pairs(ring_scene(0).pairs).disputed == frozenset()


def random_view_graph(num_images: int, pair_share: float, wrong_share: float, seed: int):
    """Random camera rotations; each pair present with ``pair_share``, and wrong (a random
    rotation) with ``wrong_share``; true pairs with 1 degree of noise per axis."""
    rng = np.random.default_rng(seed)
    world_to_camera = Rotation.random(num_images, random_state=seed).as_matrix()
    graph = LabelledGraph([], {})
    for i, j in zip(*np.triu_indices(num_images, 1), strict=True):
        if rng.random() < pair_share:
            if rng.random() < wrong_share:
                graph.add(i + 1, j + 1, random_rotation(rng), "random", rng.integers(30, 300))
            else:
                relative = perturbed(world_to_camera[j] @ world_to_camera[i].T, 1.0, rng)
                graph.add(i + 1, j + 1, relative, "true", rng.integers(30, 300))
    return graph


def test_voting_cleans_a_graph_with_more_wrong_than_true_pairs() -> None:
    """30 images and all 435 pairs, as on the held-out facade scene of issue 13, two thirds of
    them wrong. Averaging all pairs without voting first cut 20 of the 142 true pairs here;
    after voting, none."""
    graph = random_view_graph(30, 1.0, 0.65, seed=1)
    counts, _ = graph.outcome()
    total = Counter(graph.labels.values())
    assert total == {"true": 142, "random": 293}
    assert counts == {("true", True): total["true"], ("random", False): total["random"]}


def test_beliefs_report_triangles_and_errors() -> None:
    """Five images, all pairs exact but one: it closes none of its 3 triangles and loses the
    belief; each pair that shares a triangle with it closes 2 of its 3 and is trusted."""
    rng = np.random.default_rng(0)
    world_to_camera = [random_rotation(rng) for _ in range(5)]
    graph = LabelledGraph([], {})
    for i in range(5):
        for j in range(i + 1, 5):
            wrong = (i, j) == (0, 1)
            relative = random_rotation(rng) if wrong else world_to_camera[j] @ world_to_camera[i].T
            graph.add(i + 1, j + 1, relative, "random" if wrong else "true")
    _, verdicts = graph.outcome()
    beliefs = {pair_id: v.belief for pair_id, v in verdicts.items()}
    wrong_id = pycolmap.image_pair_to_pair_id(1, 2)
    assert {v.num_triangles for v in verdicts.values()} == {3}
    # Three failing triangles of trusted pairs, each about 0.2 / 0.7 times as likely for a
    # right pair as for a wrong one, or less: the prior odds of 1.5 fall below 0.04.
    assert beliefs[wrong_id] < 0.04
    assert min(b for pair_id, b in beliefs.items() if pair_id != wrong_id) > 0.99
    assert verdicts[wrong_id].reason == ROTATION
    for pair in graph.pairs:
        verdict = verdicts[pair.pair_id]
        if pair.pair_id != wrong_id:
            assert verdict.reason == CONSISTENT and verdict.rotation_error_deg < 1e-3
            error = verdict.averaged_rotation @ pair.rotation.T
            assert rotation_angle_deg(error) < 1e-3


def two_landmarks(num_cross_pairs: int) -> LabelledGraph:
    """Two landmarks of 5 images each, every pair inside one true, tied by random pairs from
    image 1 to images 6, 7, ... of the other landmark."""
    rng = np.random.default_rng(num_cross_pairs)
    graph = LabelledGraph([], {})
    for first in (1, 6):
        world_to_camera = [random_rotation(rng) for _ in range(5)]
        for a in range(5):
            for b in range(a + 1, 5):
                relative = world_to_camera[b] @ world_to_camera[a].T
                graph.add(first + a, first + b, relative, "true")
    for k in range(num_cross_pairs):
        graph.add(1, 6 + k, random_rotation(rng), "cross")
    return graph


def test_several_pairs_between_landmarks_are_all_cut() -> None:
    # At most one of them can be right (the pairs between their other ends close), so all
    # lose the belief; none is on a cycle of what is kept, where no rotation could disagree
    # with them, and they are cut as doubted.
    graph = two_landmarks(3)
    counts, _ = graph.outcome()
    assert counts == {("true", True): 20, ("cross", False): 3}


def test_a_single_pair_between_landmarks_is_a_bridge_and_kept() -> None:
    graph = two_landmarks(1)
    counts, verdicts = graph.outcome()
    assert counts == {("true", True): 20, ("cross", True): 1}
    assert verdicts[pycolmap.image_pair_to_pair_id(1, 6)].reason == BRIDGE


def test_the_graph_predicts_rotations_between_unpaired_images_but_not_across_a_bridge() -> None:
    """What recovery of pairs pairwise verification rejected rests on: inside a landmark the
    averaged rotations predict any pair's, also of two images no verified pair joins; across
    the one pair between two landmarks, which nothing confirms, they predict nothing."""
    graph = two_landmarks(1)
    truth = {(p.image_id1, p.image_id2): p.rotation for p in graph.pairs}
    graph.pairs = [p for p in graph.pairs if (p.image_id1, p.image_id2) != (2, 4)]
    decision = reject_inconsistent_pairs(graph.pairs)
    error = rotation_angle_deg(decision.predicted_rotation(2, 4) @ truth[(2, 4)].T)
    assert error < 1e-3  # degrees: exact rotations, averaged
    assert decision.predicted_rotation(4, 2) @ truth[(2, 4)] == pytest.approx(np.eye(3))
    assert decision.predicted_rotation(2, 7) is None  # across the bridge 1-6
    assert decision.predicted_rotation(1, 6) is None  # the bridge itself
    assert decision.predicted_rotation(2, 99) is None  # an image the graph has not


def test_recovery_tries_the_pairs_that_close_a_triangle_of_kept_pairs(monkeypatch) -> None:
    """A pair pairwise verification rejected is tried where a kept pair of each of its images
    reaches one third image, and not where the averaged rotations place both images but no
    third image joins them, nor across a bridge."""
    graph_module = importlib.import_module("scnet_sfm.verify.graph")
    rng = np.random.default_rng(3)
    world_to_camera = {i: random_rotation(rng) for i in range(1, 9)}
    graph = LabelledGraph([], {})
    ring = [(1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 1), (1, 3)]
    for a, b in [*ring, (7, 8), (6, 7)]:  # 7-8 hangs off the ring by the bridge 6-7
        graph.add(a, b, world_to_camera[b] @ world_to_camera[a].T, "true")
    decision = reject_inconsistent_pairs(graph.pairs)
    tried = []

    def record(database, graph, pair_id, *args):
        tried.append(pycolmap.pair_id_to_image_pair(pair_id))

    monkeypatch.setattr(graph_module, "_graph_guided_geometry", record)
    candidates = [(1, 4), (2, 5), (2, 4), (6, 8)]
    ids = [pycolmap.image_pair_to_pair_id(a, b) for a, b in candidates]
    graph_module.recover_unverified(None, None, decision, ids, GeometryOptions(), 1e-10)
    # 1-4 and 2-4 share image 3; 2-5 shares none; 6-8 shares 7, but only across the bridge.
    assert tried == [(1, 4), (2, 4)]
    assert decision.predicted_rotation(6, 8) is None


def test_invalid_pairs_and_options_are_reported() -> None:
    identity = np.eye(3)
    pair_id = pycolmap.image_pair_to_pair_id(1, 2)
    with pytest.raises(GeometryError, match="stored order"):
        GraphPair(pair_id, 2, 1, identity, 30)
    with pytest.raises(GeometryError, match="rotation"):
        GraphPair(pair_id, 1, 2, 2 * identity, 30)
    with pytest.raises(GeometryError, match="confidence"):
        GraphPair(pair_id, 1, 2, identity, 30, confidence=0)
    pair = GraphPair(pair_id, 1, 2, identity, 30)
    with pytest.raises(GeometryError, match="once"):
        reject_inconsistent_pairs([pair, pair])
    with pytest.raises(ConfigError, match="max_rotation_error_deg"):
        GraphOptions(max_rotation_error_deg=0)
    with pytest.raises(ConfigError, match="prior_right"):
        GraphOptions(prior_right=1)
    with pytest.raises(ConfigError, match="cycle_noise_deg"):
        GraphOptions(cycle_noise_deg=0)
    with pytest.raises(ConfigError, match="dispute_weight_share"):
        GraphOptions(dispute_weight_share=1)
    assert reject_inconsistent_pairs([]).verdicts == ()


@pytest.mark.parametrize(
    ("num_images", "pair_share"),
    [(200, 0.5), (1000, 0.02)],
    ids=["200 images, half of all pairs", "1000 images, 2 % of all pairs"],
)
def test_ten_thousand_pairs_take_seconds(num_images: int, pair_share: float) -> None:
    """About 10,000 pairs, 30 % of them with random rotations: dense (170,000 triangles) and
    sparse (1,300 triangles, so averaging does nearly all the work; with pycolmap's 5 L1
    rounds instead of 20 it cut 114 true pairs here)."""
    graph = random_view_graph(num_images, pair_share, 0.3, seed=0)
    assert 9_500 < len(graph.pairs) < 10_500
    start = time.perf_counter()
    counts, _ = graph.outcome()
    seconds = time.perf_counter() - start
    total = Counter(graph.labels.values())
    assert counts["random", False] >= 0.99 * total["random"]
    assert counts["true", True] >= 0.999 * total["true"]
    assert seconds < 30  # 3-4 s on two busy cores


@dataclass(frozen=True)
class UncalibratedScene:
    database_path: Path
    world_to_camera: list[np.ndarray]


def uncalibrated_scene(path: Path) -> UncalibratedScene:
    """10 images of 400 points, one pinhole camera whose true focal length is 2000 px while
    the database holds COLMAP's guess (1.2 x 1024); geometries as verify writes them.

    Not pycolmap.synthesize_dataset: its cameras all look exactly at the origin, and when the
    optical axes meet in one point, F does not determine the focal length (calibrate_view_graph
    moved the guess from 1229 to 1214 px for a true 2000 there). Here each camera looks at
    its own point of the scene.
    """
    rng = np.random.default_rng(0)
    width, height = 1024, 768
    points = rng.uniform(-2, 2, (400, 3))
    intrinsics = np.array([[2000.0, 0, width / 2], [0, 2000, height / 2], [0, 0, 1]])
    camera = pycolmap.Camera(
        camera_id=1,
        model="SIMPLE_PINHOLE",
        width=width,
        height=height,
        params=[1.2 * width, width / 2, height / 2],
    )
    world_to_camera, keypoints, visible = [], [], []
    with pycolmap.Database.open(path) as database:
        database.write_camera(camera, use_camera_id=True)
        for i in range(10):
            angle = np.pi * i / 10
            centre = 8 * np.array([np.sin(angle), rng.uniform(-0.3, 0.3), -np.cos(angle)])
            forward = rng.uniform(-1, 1, 3) - centre
            forward /= np.linalg.norm(forward)
            right = np.cross([0, -1, 0], forward)
            right /= np.linalg.norm(right)
            rotation = np.stack([right, np.cross(forward, right), forward])
            projected = (points - centre) @ rotation.T @ intrinsics.T
            pixels = projected[:, :2] / projected[:, 2:] + rng.normal(0, 0.5, (len(points), 2))
            inside = (pixels > 0).all(axis=1) & (pixels < [width, height]).all(axis=1)
            database.write_image(
                pycolmap.Image(name=f"{i}.jpg", camera_id=1, image_id=i + 1), use_image_id=True
            )
            database.write_keypoints(i + 1, pixels.astype(np.float32))
            world_to_camera.append(rotation)
            keypoints.append(pixels)
            visible.append(inside & (projected[:, 2] > 0))
        for i in range(10):
            for j in range(i + 1, 10):
                shared = np.flatnonzero(visible[i] & visible[j])
                matches = np.stack([shared, shared], axis=1).astype(np.uint32)
                database.write_matches(i + 1, j + 1, matches)
                geometry = estimate_geometry(camera, keypoints[i], camera, keypoints[j], matches)
                database.write_two_view_geometry(i + 1, j + 1, geometry)
    return UncalibratedScene(path, world_to_camera)


def rotation_errors_deg(scene: UncalibratedScene, pairs: list[GraphPair]) -> np.ndarray:
    truth = scene.world_to_camera
    return np.array(
        [
            rotation_angle_deg(truth[p.image_id2 - 1] @ truth[p.image_id1 - 1].T @ p.rotation.T)
            for p in pairs
        ]
    )


def test_calibration_makes_rotations_fit_to_judge(tmp_path: Path) -> None:
    scene = uncalibrated_scene(tmp_path / "database.db")
    with ColmapDatabase(scene.database_path) as database:
        pair_ids = database.verified_pair_ids()
        stored = read_view_graph(database, pair_ids, GraphOptions(calibrate=False)).pairs
        calibrated = read_view_graph(database, pair_ids).pairs
        camera = database.cameras()[1]
        config = database.geometry(1, 2).config
    assert len(stored) == len(calibrated) == 45
    before, after = rotation_errors_deg(scene, stored), rotation_errors_deg(scene, calibrated)
    assert not any(p.calibrated for p in stored) and all(p.calibrated for p in calibrated)
    assert before.max() > 10  # the guessed focal bends some rotations by tens of degrees
    assert after.max() < 2 and np.median(after) < np.median(before)
    # Every pair is true: judged on the guessed rotations some are off the averaged ones by
    # more than the threshold (cut, or kept as loose where their triangles confirm them);
    # calibrated, none.
    guessed = reject_inconsistent_pairs(stored).counts()
    assert guessed.get(LOOSE, 0) + guessed.get(ROTATION, 0) > 0
    assert reject_inconsistent_pairs(calibrated).counts() == {CONSISTENT: 45}
    # The user's database keeps its guess: only the scratch copy is calibrated.
    assert camera.params[0] == pytest.approx(1.2 * 1024) and not camera.has_prior_focal_length
    assert config == pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED


def test_a_camera_in_too_few_pairs_keeps_the_databases_focal_length(tmp_path: Path) -> None:
    """Calibration from few F matrices is noise: below ``min_calibration_pairs`` pairs a
    camera keeps its guess, and its pairs are posed with it."""
    scene = uncalibrated_scene(tmp_path / "database.db")
    with ColmapDatabase(scene.database_path) as database:
        pair_ids = database.verified_pair_ids()
        stored = read_view_graph(database, pair_ids, GraphOptions(calibrate=False))
        calibrated = read_view_graph(database, pair_ids, GraphOptions(min_calibration_pairs=45))
        kept = read_view_graph(database, pair_ids, GraphOptions(min_calibration_pairs=46))
    assert calibrated.cameras[1].params[0] == pytest.approx(2000, rel=0.05)  # 45 pairs: enough
    assert kept.cameras[1].params[0] == pytest.approx(1.2 * 1024)
    for guessed, posed in zip(stored.pairs, kept.pairs, strict=True):
        np.testing.assert_allclose(posed.rotation, guessed.rotation, atol=1e-6)


def test_calibrated_rotations_are_kept_unless_the_guess_closes_far_better(
    tmp_path, monkeypatch
) -> None:
    """The guessed focal (1229 px for a true 2000) closes this scene's triangles to 1.5
    degrees (25th percentile) while it bends rotations by up to tens of degrees: calibrated
    rotations that close a little worse are kept, a calibration whose rotations are noise
    falls back to the database's cameras."""
    import scnet_sfm.verify.graph as graph_module

    scene = uncalibrated_scene(tmp_path / "database.db")
    calibrate = graph_module._calibrated_rotations
    rng = np.random.default_rng(0)

    def spoilt(noise_deg: float):
        def calibrated_rotations(database, geometries, options):
            rotations, cameras = calibrate(database, geometries, options)
            noisy = {pair_id: perturbed(r, noise_deg, rng) for pair_id, r in rotations.items()}
            return noisy, cameras

        return calibrated_rotations

    with ColmapDatabase(scene.database_path) as database:
        pair_ids = database.verified_pair_ids()
        monkeypatch.setattr(graph_module, "_calibrated_rotations", spoilt(1.5))
        noisier = read_view_graph(database, pair_ids).pairs
        monkeypatch.setattr(graph_module, "_calibrated_rotations", spoilt(90.0))
        failed = read_view_graph(database, pair_ids).pairs
    assert all(p.calibrated for p in noisier)
    assert not any(p.calibrated for p in failed)


def test_a_rejected_pair_whose_inliers_fit_the_graphs_rotation_is_kept(tmp_path: Path) -> None:
    """A pair's pose can be wrong while its matches are right (little parallax, one plane):
    it stays when its own inliers fit the rotation the graph predicts, and goes when they
    fit only a rotation the graph does not predict."""
    scene = uncalibrated_scene(tmp_path / "database.db")
    truth = scene.world_to_camera
    with ColmapDatabase(scene.database_path) as database:
        graph = read_view_graph(database, database.verified_pair_ids())
        pair_id = pycolmap.image_pair_to_pair_id(1, 2)
        true_rotation = truth[1] @ truth[0].T

        def verdict(averaged: np.ndarray | None, kept: bool = False) -> GraphVerdict:
            reason = CONSISTENT if kept else ROTATION
            return GraphVerdict(pair_id, kept, reason, 3, 0.9, 40.0, averaged)

        def decided(*verdicts: GraphVerdict) -> list[tuple[bool, str]]:
            decision = keep_agreeing_pairs(
                database, graph, GraphDecision(verdicts), GeometryOptions(), 0.8
            )
            return [(v.kept, v.reason) for v in decision.verdicts]

        assert decided(verdict(true_rotation)) == [(True, AGREEING)]
        assert decided(verdict(about_z(20) @ true_rotation)) == [(False, ROTATION)]
        assert decided(verdict(None)) == [(False, ROTATION)]  # no averaging reached it
        assert decided(verdict(about_z(20), kept=True)) == [(True, CONSISTENT)]


def test_pairs_read_from_a_database_carry_counts_and_confidences(tmp_path: Path) -> None:
    scene = uncalibrated_scene(tmp_path / "database.db")
    with ColmapDatabase(scene.database_path) as database:
        first = min(database.verified_pair_ids())
        pairs = read_view_graph(
            database, [first, 12345], GraphOptions(calibrate=False), confidences={first: 0.5}
        ).pairs
        geometry = database.geometry(*pycolmap.pair_id_to_image_pair(first))
    assert [p.pair_id for p in pairs] == [first]  # a pair without geometry is left out
    assert pairs[0].num_inliers == len(geometry.inlier_matches)
    assert pairs[0].confidence == 0.5
    assert pairs[0].weight == pytest.approx(0.5 * np.sqrt(pairs[0].num_inliers))
    np.testing.assert_allclose(pairs[0].rotation, geometry.cam2_from_cam1.rotation.matrix())


def test_wrong_pairs_that_share_their_error_are_cut() -> None:
    """Photo Tourism's case: one photo of a landmark seen twice (images 6, 7) is matched to
    every view of another (images 1-5), as mutual-nearest-neighbour matches of internet photos
    are. Two of those wrong rotations (to the neighbouring views 1 and 2) share their error,
    so their triangle with the true pair 1-2 closes to 20 degrees: against random rotations
    alone that vouched for them. Every wrong pair must go, and the pair 6-7 stay."""
    rng = np.random.default_rng(0)
    graph = LabelledGraph([], {})
    world_to_camera = [random_rotation(rng) for _ in range(5)]
    world_to_camera[1] = about_z(3) @ world_to_camera[0]  # a neighbouring view
    for a in range(5):
        for b in range(a + 1, 5):
            relative = perturbed(world_to_camera[b] @ world_to_camera[a].T, 1.0, rng)
            graph.add(a + 1, b + 1, relative, "true", 400)
    graph.add(6, 7, random_rotation(rng), "true", 150)
    wrong = random_rotation(rng)  # cam6_from_cam1
    graph.add(1, 6, wrong, "cross", 150)
    # cam6_from_cam2 = wrong @ cam1_from_cam2, then 20 degrees off the cycle.
    shared = Rotation.from_rotvec(np.radians(20) * np.array([0, 1.0, 0])).as_matrix()
    graph.add(2, 6, shared @ wrong @ (world_to_camera[0] @ world_to_camera[1].T), "cross", 150)
    for image_id in range(1, 6):
        graph.add(image_id, 6, random_rotation(rng), "cross", 150)  # 1-6, 2-6 exist: skipped
        graph.add(image_id, 7, random_rotation(rng), "cross", 150)
    counts, _ = graph.outcome()
    assert counts == {("true", True): 11, ("cross", False): 10}


def test_re_verification_scores_translations_by_the_sampson_distance() -> None:
    """The candidates of a rejected pair's re-verification (all at once, as quadratic forms)
    are scored by the Sampson distance to E = [t]x R, the one the rest of the tool uses."""
    rng = np.random.default_rng(0)
    rotation = random_rotation(rng)
    rays1 = np.c_[rng.uniform(-0.6, 0.6, (200, 2)), np.ones(200)]
    rays2 = np.c_[rng.uniform(-0.6, 0.6, (200, 2)), np.ones(200)]
    translations = rng.normal(size=(7, 3))
    translations /= np.linalg.norm(translations, axis=1, keepdims=True)
    rotated = rays1 @ rotation.T
    normals, forms = np.cross(rotated, rays2), _sampson_forms(rotation, rotated, rays2)
    for column, t in enumerate(translations):
        skew = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        expected = sampson_error(skew @ rotation, rays1[:, :2], rays2[:, :2])
        squared = float(np.median(expected))  # half of the matches within
        within = _within(translations, normals, forms, squared)
        np.testing.assert_array_equal(within[:, column], expected < squared)


def test_the_pose_refined_from_the_graphs_rotation_reaches_the_true_one() -> None:
    """A pair's agreeing matches, the graph's rotation 4 degrees off: refined from it, the
    pose is the true one and explains every match; with a pixel of noise, the matches it
    explains are the ones within the threshold."""
    rng = np.random.default_rng(3)
    rotation, translation = perturbed(np.eye(3), 8.0, rng), np.array([1.0, 0.2, 0.1])
    points = np.c_[rng.uniform(-2, 2, (60, 2)), rng.uniform(4, 8, 60)]
    rays1 = points / points[:, 2:]
    seen = points @ rotation.T + translation
    rays2 = seen / seen[:, 2:]
    camera = pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 800.0, 1600, 1200)
    predicted = Rotation.from_rotvec(np.radians(4) * np.array([0, 0.6, 0.8])).as_matrix()
    found, explained = _refined_pose((camera, camera), rays1, rays2, predicted @ rotation, 4 / 800)
    assert np.degrees(Rotation.from_matrix(found @ rotation.T).magnitude()) < 0.05
    assert explained == 60
    rays2[:, :2] += rng.normal(0, 1 / 800, (60, 2))
    _, explained = _refined_pose((camera, camera), rays1, rays2, predicted @ rotation, 4 / 800)
    assert explained == 60
    _, explained = _refined_pose((camera, camera), rays1, rays2, predicted @ rotation, 0.5 / 800)
    assert 10 < explained < 50


def test_component_labels_partition_the_graph_as_its_connected_components():
    graph = importlib.import_module("scnet_sfm.verify.graph")
    # A path 5-3-0 given out of order, a triangle 1-4-6, an isolated 2 and a self-loop at 7.
    node1 = np.array([3, 4, 0, 6, 1, 7])
    node2 = np.array([5, 6, 3, 1, 4, 7])
    labels = graph._component_labels(8, node1, node2)
    components = {tuple(np.flatnonzero(labels == label)) for label in np.unique(labels)}
    assert components == {(0, 3, 5), (1, 4, 6), (2,), (7,)}
    assert sorted(np.unique(labels)) == [0, 1, 2, 3]

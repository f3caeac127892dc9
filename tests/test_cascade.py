"""The cascade: a pair that one model already explains is decided without the network, and
gets the geometry the network's path would give it."""

from __future__ import annotations

import importlib
import json

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import FixedCamera, counting_matches, facade_pair, pair_input, written_inliers

from scnet_sfm.cli import main
from scnet_sfm.errors import ConfigError
from scnet_sfm.verify import VerifyOptions, VerifyRun, verify_database
from scnet_sfm.verify.decide import decide_without_network

QUIET = VerifyRun(progress=False)


def test_a_mostly_inlier_pair_is_decided_with_its_off_plane_inliers():
    camera, keypoints1, keypoints2, kinds = facade_pair()  # 600 of 900 matches are true
    verdict = decide_without_network(
        FixedCamera(camera), pair_input(keypoints1, keypoints2), VerifyOptions()
    )
    assert verdict is not None and verdict.geometry is not None
    geometry = verdict.geometry
    assert geometry.config == pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
    inliers = np.asarray(geometry.inlier_matches)[:, 0]
    assert (kinds[inliers] == "plane").sum() > 0.95 * 420
    assert (kinds[inliers] == "off").sum() > 0.95 * 180
    assert (kinds[inliers] == "outlier").sum() < 5


def test_a_decisive_pair_is_estimated_from_a_sample_with_the_same_inliers(monkeypatch):
    """pycolmap sees a sample of the matches near the probe's model, and the geometry written
    holds the inliers of all of them, as the whole set would give."""
    decide_module = importlib.import_module("scnet_sfm.verify.decide")
    camera, keypoints1, keypoints2, kinds = facade_pair()
    item = pair_input(keypoints1, keypoints2)
    whole = decide_without_network(FixedCamera(camera), item, VerifyOptions()).geometry
    seen = []
    monkeypatch.setattr(pycolmap, "estimate_two_view_geometry", counting_matches(seen))
    monkeypatch.setattr(decide_module, "DECISIVE_SAMPLE_MATCHES", 200)
    sampled = decide_without_network(FixedCamera(camera), item, VerifyOptions()).geometry
    assert seen and max(seen) == 200
    mine, theirs = ({tuple(row) for row in g.inlier_matches} for g in (sampled, whole))
    assert len(mine ^ theirs) <= 0.01 * len(theirs)
    assert (kinds[np.asarray(sampled.inlier_matches)[:, 0]] != "outlier").sum() > 0.95 * 600


def test_a_pair_with_few_inliers_is_left_to_the_network():
    camera, keypoints1, keypoints2, _ = facade_pair()
    options = VerifyOptions()
    # 1,800 more outliers: 600 true matches of 2,700 (22 %), below the decisive share.
    rng = np.random.default_rng(1)
    noise = rng.uniform(0, 1, (1800, 4)) * [1000, 800, 1000, 800]
    item = pair_input(np.vstack([keypoints1, noise[:, :2]]), np.vstack([keypoints2, noise[:, 2:]]))
    assert decide_without_network(FixedCamera(camera), item, options) is None
    # The same pair is decisive once the share asked for is below its own.
    lenient = VerifyOptions(decisive_inlier_ratio=0.1)
    assert decide_without_network(FixedCamera(camera), item, lenient).geometry is not None


def test_a_pair_too_small_for_any_model_is_rejected_without_the_network():
    camera, keypoints1, keypoints2, kinds = facade_pair()
    rng = np.random.default_rng(2)
    noise = rng.uniform(0, 1, (25, 4)) * [1000, 800, 1000, 800]
    # 25 unrelated matches: no fundamental matrix explains 15 of them.
    verdict = decide_without_network(
        FixedCamera(camera), pair_input(noise[:, :2], noise[:, 2:]), VerifyOptions()
    )
    assert verdict is not None and verdict.geometry is None
    # 16 true matches among 25 can hold a verified model: the pair is not thrown away.
    true = np.flatnonzero(kinds == "off")[:16]
    item = pair_input(
        np.vstack([keypoints1[true], noise[16:, :2]]), np.vstack([keypoints2[true], noise[16:, 2:]])
    )
    verdict = decide_without_network(FixedCamera(camera), item, VerifyOptions())
    assert verdict is None or verdict.geometry is not None
    # Past what the probe can rule out (60 unrelated matches), the network decides.
    many = rng.uniform(0, 1, (60, 4)) * [1000, 800, 1000, 800]
    item = pair_input(many[:, :2], many[:, 2:])
    assert decide_without_network(FixedCamera(camera), item, VerifyOptions()) is None


def add_random_matches(path, pair_ids, per_match: int, seed: int = 0) -> None:
    """``per_match`` random matches more per raw match of each pair in ``pair_ids``."""
    rng = np.random.default_rng(seed)
    with pycolmap.Database.open(path) as database:
        for pair_id in pair_ids:
            image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
            matches = np.asarray(database.read_matches(image_id1, image_id2))
            sizes = [len(database.read_keypoints(i)) for i in (image_id1, image_id2)]
            extra = np.column_stack([rng.integers(0, n, per_match * len(matches)) for n in sizes])
            database.delete_matches(image_id1, image_id2)
            diluted = np.vstack([matches, extra]).astype(np.uint32)
            database.write_matches(image_id1, image_id2, diluted)


def test_the_cascade_gives_the_networks_geometries_on_a_synthetic_database(
    make_scene, tiny_weights
):
    """The optimization must not change results: the pairs it decides get the inliers the
    network's path gives them, the others exactly what the network decides."""
    fast = make_scene("fast.db", images_per_camera=4)
    full = make_scene("full.db", images_per_camera=4)
    for scene in (fast, full):  # every other pair far below the decisive share
        add_random_matches(scene.database_path, list(scene.true_inliers)[::2], per_match=3)
    scored = []

    def on_pair(item, logits, geometry):
        if logits is not None:
            scored.append(item.pair.pair_id)

    options = VerifyOptions(weights=tiny_weights, use_graph=False)
    fast_report = verify_database(fast.database_path, options, QUIET, on_pair=on_pair)
    without = VerifyOptions(weights=tiny_weights, use_graph=False, cascade=False)
    full_report = verify_database(full.database_path, without, QUIET)
    assert full_report.pairs_decisive == 0
    assert len(scored) == fast_report.pairs_total - fast_report.pairs_decisive
    assert fast_report.pairs_decisive == len(scored) == fast_report.pairs_total // 2
    fast_inliers = written_inliers(fast.database_path)
    full_inliers = written_inliers(full.database_path)
    assert fast_inliers.keys() == full_inliers.keys() == fast.true_inliers.keys()
    for pair_id, truth in fast.true_inliers.items():
        truth = {tuple(row) for row in truth}
        mine, theirs = fast_inliers[pair_id], full_inliers[pair_id]
        if pair_id in scored:
            assert mine == theirs, pair_id
        else:
            assert len(mine & theirs) >= 0.97 * len(mine | theirs), pair_id
            assert len(mine & truth) >= 0.97 * len(mine), pair_id


def test_a_failed_probe_leaves_the_pair_to_the_network(monkeypatch):
    """OpenCV's USAC can assert inside its local optimization on near-degenerate samples; that
    is no evidence against the pair, so it must not be rejected for it."""
    import cv2

    def failing(*args):
        raise cv2.error("setModelParameters: !model.empty()")

    camera, _, _, _ = facade_pair()
    noise = np.random.default_rng(3).uniform(0, 1, (25, 4)) * [1000, 800, 1000, 800]
    item = pair_input(noise[:, :2], noise[:, 2:])  # would be rejected as hopeless
    monkeypatch.setattr(cv2, "findFundamentalMat", failing)
    assert decide_without_network(FixedCamera(camera), item, VerifyOptions()) is None


def test_cli_cascade_flag_and_summary(synthetic_scene, tiny_weights, tmp_path):
    def verify(*flags):
        args = ["verify", synthetic_scene.database_path, "--weights", tiny_weights, *flags]
        return CliRunner().invoke(main, [str(a) for a in args])

    counts = {}
    for flag in ("--cascade", "--no-cascade"):
        result = verify(flag, "--output", tmp_path / f"{flag}.db", "--json")
        assert result.exit_code == 0, result.output
        counts[flag] = json.loads(result.stdout)["pairs_decisive"]
    assert counts == {"--cascade": len(synthetic_scene.true_inliers), "--no-cascade": 0}
    result = verify("--dry-run")
    assert "decided without the network" in result.output


def test_cascade_options_are_checked():
    bad_values = ({"decisive_inlier_ratio": 0.0}, {"decisive_inlier_ratio": 1.5})
    for bad in (*bad_values, {"probe_max_trials": 0}):
        with pytest.raises(ConfigError):
            VerifyOptions(**bad)
    assert VerifyOptions(decisive_inlier_ratio=1.0).decisive_inlier_ratio == 1.0

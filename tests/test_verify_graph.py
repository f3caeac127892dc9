"""The view-graph stage inside verify: it removes what the graph contradicts, journaled,
counted in the report, and never touches raw matches."""

from __future__ import annotations

import importlib
from dataclasses import replace

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import counting_matches, rrd_entities, rrd_rows
from scipy.spatial.transform import Rotation

from scnet_sfm import colmap
from scnet_sfm.cli import main
from scnet_sfm.colmap import ColmapDatabase, load_journal
from scnet_sfm.two_view import GeometryOptions
from scnet_sfm.verify import VerifyOptions, VerifyRun, verify_database, verify_view_graph
from scnet_sfm.verify.graph import AGREEING, RECOVERED, GraphOptions

# synthesize_dataset aims every camera at one point, which leaves focal lengths unobservable
# from F (see docs/verification.md): judge the stored rotations as they are.
NO_CALIBRATION = GraphOptions(calibrate=False)
QUIET = VerifyRun(progress=False, backup=False)


def plant_wrong_rotation(path, image_id1: int, image_id2: int) -> None:
    """Turn one verified pair's relative rotation by 90 degrees: a doppelganger's geometry."""
    with ColmapDatabase(path) as db:
        geometry = db.geometry(image_id1, image_id2)
        turn = pycolmap.Rotation3d(Rotation.from_euler("y", 90, degrees=True).as_quat())
        geometry.cam2_from_cam1 = pycolmap.Rigid3d(
            turn * geometry.cam2_from_cam1.rotation, geometry.cam2_from_cam1.translation
        )
        db.write_geometries([(image_id1, image_id2, geometry)])


def plant_wrong_matches(path, image_id1: int, image_id2: int) -> None:
    """Also pair each inlier with another one's partner: matches that fit no motion."""
    with ColmapDatabase(path) as db:
        geometry = db.geometry(image_id1, image_id2)
        inliers = geometry.inlier_matches.copy()
        inliers[:, 1] = np.roll(inliers[:, 1], len(inliers) // 2)
        geometry.inlier_matches = inliers
        db.write_geometries([(image_id1, image_id2, geometry)])


@pytest.fixture
def verified(make_scene, tiny_weights):
    scene = make_scene(num_cameras=3, images_per_camera=3, inlier_match_ratio=0.8)
    verify_database(
        scene.database_path, VerifyOptions(weights=tiny_weights, use_graph=False), QUIET
    )
    return scene


def wrong_pair(scene) -> int:
    with ColmapDatabase(scene.database_path) as db:
        return sorted(db.verified_pair_ids())[4]


def raw_matches(path) -> dict[int, bytes]:
    with ColmapDatabase(path) as db:
        return {pair.pair_id: pair.matches.tobytes() for pair in db.iter_pairs(db.pair_ids())}


def test_the_graph_removes_a_planted_wrong_pair_and_journals_it(verified):
    path = verified.database_path
    with ColmapDatabase(path) as db:
        before = db.verified_pair_ids()
    wrong = sorted(before)[4]
    plant_wrong_rotation(path, *pycolmap.pair_id_to_image_pair(wrong))
    plant_wrong_matches(path, *pycolmap.pair_id_to_image_pair(wrong))
    raw = raw_matches(path)
    decisions = []
    # An inlier floor no subset can reach: the pair cannot be re-verified, only rejected.
    rule = VerifyOptions(geometry=GeometryOptions(min_num_inliers=10**6))
    report = verify_view_graph(path, NO_CALIBRATION, QUIET, decisions.append, rule=rule)
    assert (report.graph_pairs, report.graph_rejected, report.graph_reverified) == (
        len(before),
        1,
        0,
    )
    assert set(decisions[0].rejected_pair_ids) == {wrong}
    with ColmapDatabase(path) as db:
        assert db.verified_pair_ids() == before - {wrong}
    assert load_journal(path)[wrong].num_inliers == 0  # a resumed run counts it as rejected
    assert raw_matches(path) == raw


def test_a_pair_with_right_inliers_and_a_wrong_pose_keeps_its_geometry(verified):
    """Its inliers fit the graph's rotation (a degenerate pairwise pose, not a wrong pair):
    where re-verification cannot help, the stored geometry stays."""
    path = verified.database_path
    wrong = wrong_pair(verified)
    image_ids = pycolmap.pair_id_to_image_pair(wrong)
    plant_wrong_rotation(path, *image_ids)
    with ColmapDatabase(path) as db:
        planted = db.geometry(*image_ids)
    decisions = []
    rule = VerifyOptions(geometry=GeometryOptions(min_num_inliers=10**6))
    report = verify_view_graph(path, NO_CALIBRATION, QUIET, decisions.append, rule=rule)
    assert (report.graph_rejected, report.graph_reverified) == (0, 0)
    verdict = next(v for v in decisions[0].verdicts if v.pair_id == wrong)
    assert verdict.kept and verdict.reason == AGREEING
    with ColmapDatabase(path) as db:
        kept = db.geometry(*image_ids)
    np.testing.assert_array_equal(kept.inlier_matches, planted.inlier_matches)


def test_a_rejected_pair_whose_matches_agree_with_the_graph_is_re_verified(verified):
    path = verified.database_path
    wrong = wrong_pair(verified)
    image_ids = pycolmap.pair_id_to_image_pair(wrong)
    with ColmapDatabase(path) as db:
        true_rotation = db.geometry(*image_ids).cam2_from_cam1.rotation.matrix()
    plant_wrong_rotation(path, *image_ids)  # its matches still hold the true geometry
    report = verify_view_graph(path, NO_CALIBRATION, QUIET)
    assert (report.graph_rejected, report.graph_reverified) == (0, 1)
    assert "re-verified 1" in report.summary()
    with ColmapDatabase(path) as db:
        recovered = db.geometry(*image_ids)
    error = Rotation.from_matrix(recovered.cam2_from_cam1.rotation.matrix() @ true_rotation.T)
    assert np.degrees(error.magnitude()) < 1.0
    assert load_journal(path)[wrong].num_inliers == len(recovered.inlier_matches)


def test_a_pose_that_pycolmap_finds_off_the_graph_is_re_verified_if_the_graphs_fits(
    verified, monkeypatch
):
    """A few dozen matches of a wide baseline can fit a second pose about as well, and
    pycolmap's RANSAC returns either: here its pose is made 40 degrees off. The pose refined
    from the graph's rotation explains as many of the matches, so the pair is re-verified
    (without that fallback, it is not)."""
    path = verified.database_path
    wrong = wrong_pair(verified)
    image_ids = pycolmap.pair_id_to_image_pair(wrong)
    plant_wrong_rotation(path, *image_ids)
    graph_module = importlib.import_module("scnet_sfm.verify.graph")
    turn = Rotation.from_euler("x", 40, degrees=True).as_matrix()
    posed = graph_module._calibrated_rotation
    monkeypatch.setattr(
        graph_module,
        "_calibrated_rotation",
        lambda *args: turn @ posed(*args),
    )
    report = verify_view_graph(path, NO_CALIBRATION, QUIET)
    assert (report.graph_rejected, report.graph_reverified) == (0, 1)
    monkeypatch.setattr(graph_module, "_refined_pose", lambda *args: (turn, 10**6))
    plant_wrong_rotation(path, *image_ids)
    report = verify_view_graph(path, NO_CALIBRATION, QUIET)
    # A refined pose outside the bound re-verifies nothing: the agreeing test keeps the pair.
    assert (report.graph_rejected, report.graph_reverified) == (0, 0)


def bury_in_random_matches(path, pair_id: int, num_true: int | None = None) -> np.ndarray:
    """Reject a verified pair as pairwise verification would, its raw matches replaced with
    ``num_true`` of its true inliers (all by default) among twelve random matches per true
    inlier (about 8 % true); returns the true inliers kept."""
    image_ids = pycolmap.pair_id_to_image_pair(pair_id)
    with ColmapDatabase(path) as db:
        inliers = db.geometry(*image_ids).inlier_matches
        sizes = [len(db.keypoints(image_id)) for image_id in image_ids]
        db.write_geometries([(*image_ids, None)])
    true = inliers[:num_true]
    rng = np.random.default_rng(0)
    noise = np.stack([rng.integers(0, size, 12 * len(inliers)) for size in sizes], axis=1)
    raw = pycolmap.Database.open(str(path))
    raw.delete_matches(*image_ids)
    raw.write_matches(*image_ids, np.concatenate([true, noise]).astype(np.uint32))
    raw.close()
    return true


def test_a_pair_pairwise_verification_rejected_is_recovered_where_the_graph_explains_it(
    verified,
):
    path = verified.database_path
    pair_id = wrong_pair(verified)
    image_ids = pycolmap.pair_id_to_image_pair(pair_id)
    with ColmapDatabase(path) as db:
        true_rotation = db.geometry(*image_ids).cam2_from_cam1.rotation.matrix()
    true = bury_in_random_matches(path, pair_id)
    decisions = []
    report = verify_view_graph(path, NO_CALIBRATION, QUIET, decisions.append)
    assert (report.graph_rejected, report.graph_recovered) == (0, 1)
    assert "recovered 1 that pairwise verification rejected" in report.summary()
    (verdict,) = [v for v in decisions[0].verdicts if v.reason == RECOVERED]
    assert verdict.pair_id == pair_id and verdict.kept
    with ColmapDatabase(path) as db:
        recovered = db.geometry(*image_ids)
    error = Rotation.from_matrix(recovered.cam2_from_cam1.rotation.matrix() @ true_rotation.T)
    assert np.degrees(error.magnitude()) < 1.0
    truth = {tuple(match) for match in true}
    inliers = [tuple(match) for match in recovered.inlier_matches]
    found = sum(match in truth for match in inliers)
    assert found >= 0.9 * len(true)
    # The random matches among them lie near their epipolar lines by chance.
    assert len(inliers) - found <= 0.05 * 12 * len(true)
    assert load_journal(path)[pair_id].num_inliers == len(inliers)


@pytest.mark.parametrize("num_true", [0, 20])
def test_a_rejected_pair_that_chance_explains_is_not_recovered(verified, num_true, monkeypatch):
    """Random matches alone (no model near the graph's rotation), or 20 true ones among them:
    they agree with the graph's rotation, and only the chance test tells them from a true
    pair's hundreds (without it the pair is recovered). A set of agreeing matches that chance
    explains is not even handed to pycolmap."""
    path = verified.database_path
    pair_id = wrong_pair(verified)
    bury_in_random_matches(path, pair_id, num_true)
    seen = []
    monkeypatch.setattr(pycolmap, "estimate_two_view_geometry", counting_matches(seen))
    report = verify_view_graph(path, NO_CALIBRATION, QUIET)
    assert report.graph_recovered == 0
    assert seen == []  # nothing else in this graph is estimated again either
    with ColmapDatabase(path) as db:
        assert pair_id not in db.verified_pair_ids()


def test_a_consistent_graph_loses_nothing_and_verify_resumes_with_the_stage(verified, tiny_weights):
    path = verified.database_path
    with ColmapDatabase(path) as db:
        before = db.verified_pair_ids()
    options = VerifyOptions(weights=tiny_weights, use_graph=True, graph=NO_CALIBRATION)
    report = verify_database(path, options, QUIET)  # every pair done: only the stage runs
    assert report.pairs_skipped == report.pairs_total
    assert (report.graph_pairs, report.graph_rejected) == (len(before), 0)
    assert "the view graph rejected 0 of" in report.summary()
    assert report.to_dict()["graph_rejected"] == 0


def test_the_stage_runs_by_default_once_and_again_after_an_interruption(verified, tiny_weights):
    path = verified.database_path
    options = VerifyOptions(weights=tiny_weights, graph=NO_CALIBRATION)
    assert VerifyOptions().use_graph
    first = verify_database(path, options, QUIET)  # every pair done: only the stage runs
    assert first.graph_pairs > 0 and "view graph" in first.summary()
    assert colmap.graph_is_current(path)
    journal = colmap.journal_path(path).read_bytes()
    again = verify_database(path, options, QUIET)  # nothing changed since: nothing runs
    assert again.graph_pairs == 0 and colmap.journal_path(path).read_bytes() == journal
    # A kill before the stage's last line: the next run runs it again over what is left.
    colmap.journal_path(path).write_bytes(journal.rsplit(b"{", 1)[0])
    assert not colmap.graph_is_current(path)
    resumed = verify_database(path, options, QUIET)
    assert resumed.graph_pairs > 0 and colmap.graph_is_current(path)
    off = verify_database(path, replace(options, use_graph=False), QUIET)
    assert off.graph_pairs == 0 and "view graph" not in off.summary()


def test_cli_graph_flag_and_dry_run(verified, tiny_weights):
    path = verified.database_path
    with ColmapDatabase(path) as db:
        wrong = sorted(db.verified_pair_ids())[2]
    plant_wrong_rotation(path, *pycolmap.pair_id_to_image_pair(wrong))
    args = ["verify", str(path), "--weights", str(tiny_weights), "--graph", "--json", "--dry-run"]
    args += ["--set", "graph.calibrate=false"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert '"graph_reverified": 1' in result.output
    assert '"graph_recovered": 0' in result.output
    with ColmapDatabase(path) as db:
        assert wrong in db.verified_pair_ids()  # a dry run changes nothing


def test_disputed_pairs_are_counted_named_and_kept_as_decided(verified, monkeypatch):
    """The report names the images of the pairs two near-equal explanations decided
    differently (tests/test_graph.py makes such graphs); the decision itself stands."""
    import scnet_sfm.verify as verify_module

    path = verified.database_path
    with ColmapDatabase(path) as db:
        disputed = sorted(db.verified_pair_ids())[1]
        names = {image_id: image.name for image_id, image in db.images().items()}
        verified_before = db.verified_pair_ids()
    decide = verify_module.reject_inconsistent_pairs
    monkeypatch.setattr(
        verify_module,
        "reject_inconsistent_pairs",
        lambda pairs, options: replace(decide(pairs, options), disputed=frozenset({disputed})),
    )
    report = verify_view_graph(path, NO_CALIBRATION, QUIET)
    images = sorted(names[i] for i in pycolmap.pair_id_to_image_pair(disputed))
    assert (report.graph_disputed, report.graph_disputed_images) == (1, images)
    assert "1 pair among 2 images decided on a near tie" in report.summary()
    assert report.to_dict()["graph_disputed_images"] == images
    with ColmapDatabase(path) as db:
        assert db.verified_pair_ids() == verified_before  # reported, not removed


def test_view_graph_recording(verified, tmp_path):
    pytest.importorskip("rerun")
    from scnet_sfm import viz

    rrd = tmp_path / "graph.rrd"
    plant_wrong_rotation(
        verified.database_path, *pycolmap.pair_id_to_image_pair(wrong_pair(verified))
    )
    with ColmapDatabase(verified.database_path) as db:
        names = {image_id: image.name for image_id, image in db.images().items()}
        buried = sorted(db.verified_pair_ids())[2]
    bury_in_random_matches(verified.database_path, buried)
    with viz.recording(rrd) as opened:
        verify_view_graph(
            verified.database_path,
            NO_CALIBRATION,
            VerifyRun(progress=False, dry_run=True),
            on_graph=lambda decision: viz.log_view_graph(
                opened, replace(decision, disputed=frozenset({buried})), names
            ),
        )
    found = rrd_entities(rrd)
    assert "Points2D:positions" in found["/verify/graph/images"]
    assert "LineStrips2D:strips" in found["/verify/graph/kept"]
    assert len(rrd_rows(rrd, "/verify/graph/rejected", "LineStrips2D:strips")[0]) == 1
    assert rrd_rows(rrd, "/verify/graph/rejected", "LineStrips2D:labels")[0] == ["rotation"]
    assert len(rrd_rows(rrd, "/verify/graph/recovered", "LineStrips2D:strips")[0]) == 1
    assert len(rrd_rows(rrd, "/verify/graph/disputed", "LineStrips2D:strips")[0]) == 1


def test_the_stage_judges_colmaps_own_verification_which_stores_no_poses(make_scene):
    # COLMAP's verification with its defaults stores no relative pose for uncalibrated pairs.
    scene = make_scene(num_cameras=3, images_per_camera=3, prior_focal_length=False)
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = 2
    pycolmap.geometric_verification(scene.database_path, verifier_options=verifier)
    with ColmapDatabase(scene.database_path) as db:
        verified = db.verified_pair_ids()
        poses = [db.geometry(*pycolmap.pair_id_to_image_pair(p)).cam2_from_cam1 for p in verified]
    assert verified and all(pose is None for pose in poses)
    report = verify_view_graph(scene.database_path, NO_CALIBRATION, QUIET)
    assert report.graph_pairs == len(verified)
    # Posed for the graph, not written back: only re-verified pairs hold a new geometry.
    with ColmapDatabase(scene.database_path) as db:
        after = [db.geometry(*pycolmap.pair_id_to_image_pair(p)) for p in db.verified_pair_ids()]
    assert sum(g.cam2_from_cam1 is not None for g in after) == report.graph_reverified

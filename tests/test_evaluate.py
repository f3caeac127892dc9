"""Evaluation: metrics on cases with known answers, ground-truth loading, the evaluate command."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import write_gt_json

from scnet_sfm import colmap
from scnet_sfm import evaluate as ev
from scnet_sfm.cli import main
from scnet_sfm.colmap import ColmapDatabase
from scnet_sfm.errors import DatabaseError

# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A synthetic database with COLMAP's own (true) geometries and its ground truth in both
    formats. Pinhole cameras without noise, so that gt.json describes them exactly."""
    root = tmp_path_factory.mktemp("scene")
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 2
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = 3
    options.num_points3D = 200
    options.inlier_match_ratio = 0.7
    options.camera_model_id = pycolmap.CameraModelId.PINHOLE
    options.camera_params = [1280.0, 1280.0, 512.0, 384.0]
    options.camera_has_prior_focal_length = True
    with pycolmap.Database.open(root / "db.db") as database:
        reconstruction = pycolmap.synthesize_dataset(options, database)
    (root / "model").mkdir()
    reconstruction.write(root / "model")
    (root / "text").mkdir()
    reconstruction.write_text(root / "text")
    write_gt_json(reconstruction, root / "gt.json")
    return {
        "db": root / "db.db",
        "model": root / "model",
        "text": root / "text",
        "json": root / "gt.json",
    }


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained tiny SC-Net: these tests check the plumbing of logits, not their quality."""
    import torch

    from scnet_sfm.model import SCNet, SCNetConfig
    from scnet_sfm.model.weights import save_weights

    torch.manual_seed(0)
    config = SCNetConfig.preset("tiny")
    path = tmp_path_factory.mktemp("weights") / "random.safetensors"
    return save_weights(SCNet(config).eval(), path)


@pytest.fixture
def db_copy(scene, tmp_path) -> Path:
    path = tmp_path / "copy.db"
    colmap.copy_database(scene["db"], path)
    return path


# --------------------------------------------------------------------------- scores


def test_pair_scores_f_score_and_bad_pairs():
    good = ev.PairPrediction("a", "b", 100, 50, True, 50, 50, 0.0, 0.0)
    bad = ev.PairPrediction("a", "c", 100, 0, False, 40, 4, 30.0, 10.0)
    rejected = ev.PairPrediction("b", "c", 100, 40, True, 0, 0)
    scores = ev.score_predictions([good, bad, rejected], ev.EvaluateOptions())
    assert (scores.pairs, scores.overlap_pairs, scores.verified_pairs) == (3, 2, 2)
    assert scores.bad_pairs == 1  # non-overlapping pairs still count when verified
    # 1 for the good pair, 0 for the rejected one
    assert scores.mean_pair_f_score == pytest.approx(0.5)
    assert scores.auc[5.0] == pytest.approx(50.0)  # percent
    assert scores.map[5.0] == pytest.approx(50.0)
    assert math.isinf(rejected.pose_error)
    assert bad.pose_error == 30.0


def test_mean_pair_f_differs_from_the_f_of_means():
    # precision 1, recall 0.5 (F 2/3) and precision 0.5, recall 1 (F 2/3): the mean of the
    # per-pair F is 2/3, while F of the mean precision and recall (0.75, 0.75) would be 0.75.
    high_precision = ev.PairPrediction("a", "b", 100, 20, True, 10, 10)
    high_recall = ev.PairPrediction("a", "c", 100, 10, True, 20, 10)
    scores = ev.score_predictions([high_precision, high_recall], ev.EvaluateOptions())
    assert (scores.precision, scores.recall) == pytest.approx((0.75, 0.75))
    assert scores.mean_pair_f_score == pytest.approx(2 / 3)


def test_no_overlapping_pair_scores_zero():
    scores = ev.score_predictions([], ev.EvaluateOptions())
    assert scores.mean_pair_f_score == scores.precision == 0.0
    assert scores.auc[5.0] == scores.map[20.0] == 0.0
    assert math.isinf(scores.median_pose_error)


def test_sweep_with_perfect_logits():
    labels = np.array([True, True, False, False])
    truth = ev.PairTruth("a", "b", np.zeros((4, 2), np.uint32), labels, overlap=True)
    sweep = ev.sweep_logit_threshold({1: truth}, {1: np.array([3.0, 1.0, -1.0, -3.0])}, [0.0, 2.0])
    assert sweep.mean_pair_f_score == pytest.approx((1.0, 2 / 3))
    assert sweep.precision == pytest.approx((1.0, 1.0))
    assert sweep.recall == pytest.approx((1.0, 0.5))


def test_sweep_counts_a_pair_without_logits_as_predicting_nothing():
    labels = np.array([True, False])
    truths = {
        1: ev.PairTruth("a", "b", np.zeros((2, 2), np.uint32), labels, overlap=True),
        2: ev.PairTruth("a", "c", np.zeros((2, 2), np.uint32), labels, overlap=True),
        3: ev.PairTruth("b", "c", np.zeros((2, 2), np.uint32), labels, overlap=False),
    }
    sweep = ev.sweep_logit_threshold(truths, {1: np.array([1.0, -1.0])}, [0.0])
    assert sweep.mean_pair_f_score == pytest.approx((0.5,))  # pair 2 scores 0, 3 is left out
    assert ev.sweep_logit_threshold({}, {}, [0.0, 1.0]).recall == (0.0, 0.0)


# --------------------------------------------------------------------------- alignment


def test_sim3_alignment_recovers_a_known_transform(scene):
    gt = ev.load_ground_truth(scene["model"])
    moved = pycolmap.Reconstruction(scene["model"])
    rotation = pycolmap.Rotation3d(np.array([0.3, -0.2, 0.5]))
    moved_from_gt = pycolmap.Sim3d(2.5, rotation, np.array([1.0, -2.0, 0.5]))
    moved.transform(moved_from_gt)
    gt_from_moved, names = ev.align_to_ground_truth(moved, gt)
    assert len(names) == 6
    assert gt_from_moved.scale == pytest.approx(1 / 2.5)
    np.testing.assert_allclose(gt_from_moved.matrix(), moved_from_gt.inverse().matrix(), atol=1e-9)
    scores = ev.evaluate_reconstruction(moved, gt)
    assert scores.registered_images == scores.aligned_images == 6
    assert scores.centre_error_max < 1e-9
    assert scores.rotation_error_max < 1e-6
    assert scores.mean_track_length > 2


def test_reconstruction_with_fewer_than_three_images_has_infinite_errors(scene):
    gt = ev.load_ground_truth(scene["model"])
    partial = pycolmap.Reconstruction(scene["model"])
    for frame_id in list(partial.reg_frame_ids())[2:]:
        partial.deregister_frame(frame_id)
    scores = ev.evaluate_reconstruction(partial, gt)
    assert scores.registered_images == 2
    assert math.isinf(scores.centre_error_median)


# --------------------------------------------------------------------------- ground truth


@pytest.mark.parametrize("form", ["model", "text", "json"])
def test_ground_truth_formats_agree(scene, form):
    gt = ev.load_ground_truth(scene[form])
    reference = pycolmap.Reconstruction(scene["model"])
    assert len(gt.views) == 6
    for image in reference.images.values():
        view = gt.views[image.name]
        np.testing.assert_allclose(view.camera.params, [1280, 1280, 512, 384])
        np.testing.assert_allclose(
            view.cam_from_world.matrix(), image.cam_from_world().matrix(), atol=1e-9
        )
    assert (gt.views[image.name].point3D_ids is None) == (form == "json")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("not json", "cannot read"),
        ("[]", "must map image names"),
        ('{"a.jpg": {"K": [[1, 0, 0]], "R": [], "t": [0, 0, 0]}}', "needs K"),
        (
            '{"a.jpg": {"K": [[1, 0, 0]], "R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,0], '
            '"width": 10, "height": 10}}',
            r"needs K.*K is \(1, 3\)",
        ),
        (
            '{"a.jpg": {"K": [[1,0,0],[0,1,0],[0,0,1]], "R": [[2,0,0],[0,1,0],[0,0,1]], '
            '"t": [0,0,0], "width": 10, "height": 10}}',
            "not a rotation",
        ),
    ],
)
def test_bad_gt_json_is_one_clear_error(tmp_path, content, message):
    path = tmp_path / "gt.json"
    path.write_text(content)
    with pytest.raises(ev.EvaluationError, match=message):
        ev.load_ground_truth(path)


def test_folder_without_model_is_an_error(tmp_path):
    with pytest.raises(ev.EvaluationError, match="not a COLMAP sparse model"):
        ev.load_ground_truth(tmp_path)
    with pytest.raises(ev.EvaluationError, match="not found"):
        ev.load_ground_truth(tmp_path / "missing")


def test_unreadable_model_is_one_clear_error(scene, tmp_path):
    for name in ("cameras.bin", "images.bin"):
        (tmp_path / name).write_bytes(b"not a model")
    with pytest.raises(DatabaseError, match="holds no readable COLMAP model"):
        ev.load_ground_truth(tmp_path)
    with pytest.raises(DatabaseError, match="sparse model folder not found"):
        ev.evaluate(
            scene["db"],
            scene["model"],
            model_path=tmp_path / "missing",
            predictions_path=tmp_path / "p.json",
        )


# --------------------------------------------------------------------------- evaluate_database


@pytest.mark.parametrize("form", ["model", "json"])
def test_colmaps_own_geometries_score_perfectly(scene, tmp_path, form):
    gt = ev.load_ground_truth(scene[form])
    evaluation = ev.evaluate_database(
        scene["db"], gt, predictions_path=tmp_path / "predictions.json"
    )
    s = evaluation.pairs
    assert s.pairs == s.overlap_pairs == s.verified_pairs == 15
    assert s.auc == pytest.approx({5.0: 100.0, 10.0: 100.0, 20.0: 100.0}, abs=0.01)
    assert s.map == pytest.approx({5.0: 100.0, 20.0: 100.0})
    assert s.precision == 1.0
    assert s.bad_pairs == 0
    # Random outliers that happen to lie within 4 px of their epipolar line are GT inliers by
    # definition, so recall stays just below 1.
    assert s.recall > 0.99


def test_known_rotation_error_end_to_end(scene, tmp_path):
    reconstruction = pycolmap.Reconstruction(scene["model"])
    tilted = next(iter(reconstruction.images.values())).name
    gt = ev.load_ground_truth(write_gt_json(reconstruction, tmp_path / "gt.json", {tilted: 3.0}))
    evaluation = ev.evaluate_database(scene["db"], gt, predictions_path=tmp_path / "p.json")
    for pair in evaluation.predictions:
        expected = 3.0 if tilted in (pair.image1, pair.image2) else 0.0
        assert pair.rotation_error == pytest.approx(expected, abs=1e-3)


def test_rejected_and_wrong_pairs(scene, db_copy, tmp_path):
    gt = ev.load_ground_truth(scene["model"])
    with ColmapDatabase(db_copy) as db:
        pairs = db.raw_pairs()
        wrong, rejected = pairs[0], pairs[1]
        true = {tuple(m) for m in db.geometry(wrong.image_id1, wrong.image_id2).inlier_matches}
        outliers = np.array([m for m in wrong.matches.tolist() if tuple(m) not in true])
        geometry = pycolmap.TwoViewGeometry()
        geometry.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
        geometry.F = np.eye(3)
        geometry.inlier_matches = outliers.astype(np.uint32)
        db.write_geometries(
            [
                (wrong.image_id1, wrong.image_id2, geometry),
                (rejected.image_id1, rejected.image_id2, None),
            ]
        )
    evaluation = ev.evaluate_database(db_copy, gt, raw_path=scene["db"])
    assert evaluation.predictions_path == Path(f"{db_copy}{ev.PREDICTIONS_SUFFIX}")
    assert evaluation.pairs.bad_pairs == 1
    assert evaluation.pairs.verified_pairs == 14
    by_pair = {(p.image1, p.image2): p for p in evaluation.predictions}
    names = {i: image.name for i, image in pycolmap.Reconstruction(scene["model"]).images.items()}
    assert math.isinf(by_pair[names[rejected.image_id1], names[rejected.image_id2]].pose_error)
    assert evaluation.pairs.auc[5.0] < 100 * 14 / 15


def test_scores_come_from_the_cache_until_inputs_change(scene, tmp_path):
    gt = ev.load_ground_truth(scene["model"])
    cache = tmp_path / "cache.json"
    ev.evaluate_database(scene["db"], gt, predictions_path=cache)
    document = json.loads(cache.read_text())
    for row in document["pairs"]:
        row["rotation_error"] = None  # as if every pose had failed
    cache.write_text(json.dumps(document))
    assert ev.evaluate_database(scene["db"], gt, predictions_path=cache).pairs.auc[5.0] == 0
    options = ev.EvaluateOptions(label_threshold_px=2.0)  # new options: predicted again
    again = ev.evaluate_database(scene["db"], gt, options=options, predictions_path=cache)
    assert again.pairs.auc[5.0] == pytest.approx(100, abs=0.01)


def test_other_keypoints_are_refused(scene, tmp_path):
    other = tmp_path / "other.db"
    pycolmap.set_random_seed(1)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_frames_per_rig = 3
    with pycolmap.Database.open(other) as database:
        pycolmap.synthesize_dataset(options, database)
    with pytest.raises(ev.EvaluationError, match="other keypoints"):
        ev.evaluate_database(other, ev.load_ground_truth(scene["model"]), raw_path=scene["db"])


def test_read_only_access_leaves_the_database_byte_identical(scene, tmp_path):
    path = tmp_path / "db.db"
    shutil.copyfile(scene["db"], path)
    before = path.read_bytes()
    with colmap.open_read_only(path) as reader:
        assert len(reader.matches()) == 15
        assert len(reader.inlier_matches()) == 15
        assert reader.cameras()[1].model == pycolmap.CameraModelId.PINHOLE
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db.db"]


# --------------------------------------------------------------------------- command line


def test_cli_evaluate_json_with_model_and_plots(scene, tmp_path):
    args = [
        "evaluate",
        str(scene["db"]),
        "--gt",
        str(scene["json"]),
        "--model",
        str(scene["model"]),
    ]
    args += [
        "--plots",
        str(tmp_path / "plots"),
        "--predictions",
        str(tmp_path / "p.json"),
        "--json",
    ]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    output = json.loads(result.output)
    assert output["pairs"]["auc"]["5.0"] == pytest.approx(100, abs=0.01)
    assert output["reconstruction"]["registered_images"] == 6
    assert (tmp_path / "plots" / "pose_error_curves.png").stat().st_size > 0


def test_cli_evaluate_errors_are_one_line(scene, tmp_path):
    result = CliRunner().invoke(main, ["evaluate", str(scene["db"]), "--gt", str(tmp_path)])
    assert result.exit_code == 1
    assert result.output.startswith("Error:")
    assert len(result.output.strip().splitlines()) == 1


def test_cli_evaluate_sweeps_logits_with_weights(scene, random_weights, tmp_path):
    args = [
        "evaluate",
        str(scene["db"]),
        "--gt",
        str(scene["model"]),
        "--weights",
        str(random_weights),
    ]
    args += ["--device", "cpu", "--plots", str(tmp_path), "--predictions", str(tmp_path / "p.json")]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "SC-Net logit sweep: best mean per-pair F" in result.output
    assert (tmp_path / "f_score_vs_threshold.png").is_file()


def test_umeyama_aligns_coplanar_centres() -> None:
    """The true centres of a rendered ring lie in one plane, where pycolmap's estimate_sim3d
    gives up; three non-collinear points determine the similarity."""
    from scnet_sfm.evaluate.reconstruction import umeyama

    angles = np.linspace(0, 2 * np.pi, 7, endpoint=False)
    target = 13 * np.c_[np.sin(angles), np.zeros(7), np.cos(angles)]
    c, s = np.cos(0.7), np.sin(0.7)
    rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    source = (target - [1.0, 2.0, 3.0]) @ rotation / 4.0  # target = 4 R source + (1, 2, 3)
    assert pycolmap.estimate_sim3d(source, target) is None
    aligned = umeyama(source, target)
    assert aligned.scale == pytest.approx(4.0)
    assert np.allclose(np.array([aligned * point for point in source]), target, atol=1e-9)
    noisy = source + np.random.default_rng(0).normal(scale=0.01, size=source.shape)
    fit = umeyama(noisy, target)
    residual = np.abs(np.array([fit * point for point in noisy]) - target).max()
    assert 0 < residual < 0.2

"""`scnet-sfm verify`: accuracy on synthetic databases, safety on bad input, resume after kill."""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import signal
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import (
    FixedCamera,
    facade_pair,
    pair_input,
    start_verify,
    wait_for_journal_lines,
    written_inliers,
)

from scnet_sfm.cli import main
from scnet_sfm.colmap import ColmapDatabase, journal_path
from scnet_sfm.config import from_mapping
from scnet_sfm.verify import VerifyOptions, VerifyRun, verify_database

QUIET = VerifyRun(progress=False)


def digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def run_cli(*args: str):
    result = CliRunner().invoke(main, [str(a) for a in args])
    return result


def raw_matches(path: Path) -> dict[int, bytes]:
    with ColmapDatabase(path) as db:
        return {p.pair_id: p.matches.tobytes() for p in db.iter_pairs()}


def precision_recall(scene, written) -> tuple[float, float]:
    tp = fp = fn = 0
    for pair_id, truth in scene.true_inliers.items():
        truth = {tuple(r) for r in truth}
        found = written.get(pair_id, set())
        tp += len(found & truth)
        fp += len(found - truth)
        fn += len(truth - found)
    return tp / max(tp + fp, 1), tp / max(tp + fn, 1)


@pytest.mark.parametrize(
    ("mode", "min_precision", "min_recall"),
    [
        ("hybrid", 0.97, 0.9),
        ("threshold", 0.75, 0.7),
    ],
)
def test_verify_recovers_true_inliers_and_mapping_registers_all(
    make_scene, tiny_weights, tmp_path, mode, min_precision, min_recall
):
    scene = make_scene(inlier_match_ratio=0.4, images_per_camera=4)
    matches_before = raw_matches(scene.database_path)
    # Every pair through the network: the modes are what is measured here.
    options = VerifyOptions(weights=tiny_weights, mode=mode, cascade=False)
    report = verify_database(scene.database_path, options, QUIET)
    assert report.pairs_total == len(scene.true_inliers)
    assert report.pairs_verified == report.pairs_total
    precision, recall = precision_recall(scene, written_inliers(scene.database_path))
    assert precision >= min_precision and recall >= min_recall, (precision, recall)
    assert raw_matches(scene.database_path) == matches_before
    assert Path(report.backup).is_file()

    output = tmp_path / f"sparse-{mode}"
    output.mkdir()
    models = pycolmap.incremental_mapping(scene.database_path, tmp_path, output)
    assert len(models) == 1
    assert models[0].num_reg_images() == scene.reconstruction.num_reg_images()


def test_cli_verify_json_summary_and_output_copy(synthetic_scene, tiny_weights, tmp_path):
    before = digest(synthetic_scene.database_path)
    out = tmp_path / "verified.db"
    result = run_cli(
        "verify",
        synthetic_scene.database_path,
        "--weights",
        tiny_weights,
        "--output",
        out,
        "--json",
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["pairs_verified"] == len(synthetic_scene.true_inliers)
    assert summary["pairs_per_second"] > 0
    # Loading the weights is timed apart (start-up), inside the run's seconds.
    assert 0 < summary["network_seconds"] < summary["seconds"]
    assert digest(synthetic_scene.database_path) == before  # the input is untouched
    assert len(written_inliers(out)) == len(synthetic_scene.true_inliers)


def test_dry_run_writes_nothing(synthetic_scene, tiny_weights):
    before = digest(synthetic_scene.database_path)
    result = run_cli(
        "verify", synthetic_scene.database_path, "--weights", tiny_weights, "--dry-run"
    )
    assert result.exit_code == 0, result.output
    assert "dry run" in result.stdout
    assert digest(synthetic_scene.database_path) == before
    assert not journal_path(synthetic_scene.database_path).exists()
    assert not list(synthetic_scene.database_path.parent.glob("*.bak*"))


def test_rerun_skips_verified_pairs_unless_overwrite(synthetic_scene, tiny_weights):
    options = VerifyOptions(weights=tiny_weights)
    run = VerifyRun(progress=False, backup=False)
    first = verify_database(synthetic_scene.database_path, options, run)
    again = verify_database(synthetic_scene.database_path, options, run)
    assert again.pairs_skipped == first.pairs_total
    assert again.pairs_verified + again.pairs_rejected == 0
    forced = verify_database(
        synthetic_scene.database_path,
        options,
        VerifyRun(progress=False, backup=False, overwrite=True),
    )
    assert forced.pairs_verified == first.pairs_verified


def test_pairs_with_fewer_than_eight_matches_are_rejected(synthetic_scene, tiny_weights):
    path = synthetic_scene.database_path
    pair_id = min(synthetic_scene.true_inliers)
    image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
    with pycolmap.Database.open(path) as db:
        few = np.asarray(db.read_matches(image_id1, image_id2))[:5]
        db.delete_matches(image_id1, image_id2)
        db.write_matches(image_id1, image_id2, few)
    report = verify_database(path, VerifyOptions(weights=tiny_weights), QUIET)
    assert report.pairs_rejected >= 1
    assert pair_id not in written_inliers(path)


# ------------------------------------------------------------------------------- bad input


def make_not_colmap(tmp_path: Path) -> Path:
    path = tmp_path / "other.db"
    with contextlib.closing(sqlite3.connect(path)) as connection, connection:
        connection.execute("CREATE TABLE things (x INTEGER)")
    return path


def make_no_matches(make_scene) -> Path:
    path = make_scene("empty.db").database_path
    with pycolmap.Database.open(path) as db:
        db.clear_matches()
    return path


def make_nan_keypoints(make_scene) -> Path:
    path = make_scene("nan.db").database_path
    with pycolmap.Database.open(path) as db:
        keypoints = np.asarray(db.read_keypoints(1)).copy()
        keypoints[3, 0] = np.nan
        keypoints[4, 1] = np.inf
        db.update_keypoints(1, keypoints.astype(np.float32))
    return path


def make_missing_keypoints(make_scene) -> Path:
    path = make_scene("nokp.db").database_path
    with contextlib.closing(sqlite3.connect(path)) as connection, connection:
        connection.execute("DELETE FROM keypoints WHERE image_id = 2")
    return path


BAD_DATABASES = {
    "missing": (lambda t, m: t / "nope.db", "not found"),
    "directory": (lambda t, m: t, "is a directory"),
    "not sqlite": (
        lambda t, m: (t / "x.db").write_bytes(b"hello" * 100) and t / "x.db",
        "not an SQLite file",
    ),
    "not colmap": (lambda t, m: make_not_colmap(t), "not a COLMAP database"),
    "no matches": (lambda t, m: make_no_matches(m), "no matches"),
    "nan keypoints": (lambda t, m: make_nan_keypoints(m), "NaN or infinite keypoints"),
    "no keypoints": (lambda t, m: make_missing_keypoints(m), "have no keypoints"),
}


@pytest.mark.parametrize("case", sorted(BAD_DATABASES))
def test_bad_database_is_one_line_and_unchanged(case, tmp_path, make_scene, tiny_weights):
    build, message = BAD_DATABASES[case]
    path = build(tmp_path, make_scene)
    before = digest(path) if Path(path).is_file() else None
    listing = sorted(p.name for p in Path(tmp_path).iterdir())
    result = run_cli("verify", path, "--weights", tiny_weights)
    assert result.exit_code == 1
    assert message in result.stderr
    assert "Traceback" not in result.output
    assert len(result.stderr.strip().splitlines()) == 1
    if before is not None:
        assert digest(path) == before
    assert sorted(p.name for p in Path(tmp_path).iterdir()) == listing  # no backup, no journal


def test_locked_database_is_refused_unchanged(synthetic_scene, tiny_weights):
    path = synthetic_scene.database_path
    before = digest(path)
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    try:
        result = run_cli("verify", path, "--weights", tiny_weights)
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert result.exit_code == 1
    assert "locked by another process" in result.stderr
    assert digest(path) == before


@pytest.mark.parametrize("kind", ["missing", "corrupt", "other architecture"])
def test_bad_weights_are_one_line_and_database_unchanged(kind, synthetic_scene, tmp_path):
    weights = tmp_path / "w.safetensors"
    if kind == "corrupt":
        weights.write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}garbage")
    elif kind == "other architecture":
        from safetensors.numpy import save_file

        save_file(
            {"layer.weight": np.zeros((2, 2), np.float32)}, str(weights), metadata={"config": "{}"}
        )
    before = digest(synthetic_scene.database_path)
    result = run_cli("verify", synthetic_scene.database_path, "--weights", weights)
    assert result.exit_code == 1
    assert len(result.stderr.strip().splitlines()) == 1
    assert "Traceback" not in result.output
    assert digest(synthetic_scene.database_path) == before
    assert not list(synthetic_scene.database_path.parent.glob("*.bak*"))


# ------------------------------------------------------------------------------- kill -9


def test_kill_during_run_leaves_consistent_database_and_rerun_completes(
    make_scene, tiny_weights, tmp_path
):
    scene = make_scene(images_per_camera=5)  # 10 images, 45 pairs
    path = scene.database_path
    matches_before = raw_matches(path)
    process = start_verify(path, tiny_weights, "--batch-size", "1", "--no-backup")
    wait_for_journal_lines(path, process, 3)
    assert process.poll() is None, "verify finished before it could be killed"
    process.send_signal(signal.SIGKILL)
    process.wait()

    with contextlib.closing(sqlite3.connect(path)) as connection, connection:
        assert connection.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert raw_matches(path) == matches_before
    report = verify_database(
        path, VerifyOptions(weights=tiny_weights), VerifyRun(progress=False, backup=False)
    )
    assert report.pairs_skipped >= 3
    assert report.pairs_skipped + report.pairs_verified + report.pairs_rejected == 45
    assert len(written_inliers(path)) == report.pairs_skipped + report.pairs_verified


@pytest.mark.parametrize("name", ["hybrid", "threshold"])
def test_verify_yaml_presets_load(name):
    from scnet_sfm.config import load_options

    options = load_options(VerifyOptions, "verify", name)
    assert options.mode == name
    assert options.geometry.min_num_inliers == 15


def test_verify_options_reject_unknown_keys():
    from scnet_sfm.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown VerifyOptions key"):
        from_mapping(VerifyOptions, {"moed": "hybrid"})
    with pytest.raises(ConfigError, match="unknown GeometryOptions key"):
        from_mapping(VerifyOptions, {"geometry": {"max_error": 3}})


def test_hybrid_keeps_off_plane_inliers_the_network_pruned():
    from scnet_sfm.colmap import ImagePair
    from scnet_sfm.inputs import PairInput
    from scnet_sfm.verify.decide import decide

    camera, keypoints1, keypoints2, kinds = facade_pair()
    matches = np.repeat(np.arange(len(kinds), dtype=np.uint32)[:, None], 2, axis=1)
    pair = ImagePair(pycolmap.image_pair_to_pair_id(1, 2), 1, 2, matches)
    item = PairInput(
        pair,
        np.zeros((len(kinds), 4), np.float32),
        np.ones(len(kinds), bool),
        keypoints1,
        keypoints2,
    )
    # The network is sure of the facade only: pruning leaves a planar-looking set.
    logits = np.where(kinds == "plane", 5.0, -5.0)
    geometry = decide(FixedCamera(camera), item, logits, VerifyOptions(mode="hybrid"))
    inliers = np.asarray(geometry.inlier_matches)[:, 0]
    assert geometry.config == pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
    assert (kinds[inliers] == "off").sum() > 0.95 * 180
    assert (kinds[inliers] == "outlier").sum() < 5
    # A truly planar scene stays planar: only the facade, no off-plane points.
    facade = kinds != "off"
    item = PairInput(
        ImagePair(pair.pair_id, 1, 2, matches[facade]),
        item.corr[facade],
        item.valid[facade],
        keypoints1,
        keypoints2,
    )
    geometry = decide(FixedCamera(camera), item, logits[facade], VerifyOptions())
    assert geometry.config == pycolmap.TwoViewGeometryConfiguration.PLANAR


def test_chance_test_rejects_what_random_matches_explain_and_keeps_a_weak_true_pair():
    from scnet_sfm.verify.decide import decide

    camera = pycolmap.Camera(
        model="SIMPLE_PINHOLE", width=640, height=480, params=[600.0, 320.0, 240.0]
    )
    rng = np.random.default_rng(3)
    # Unrelated images: 600 mutual-nearest-neighbour matches at random positions. COLMAP's
    # RANSAC on all of them (the path of a pair the network could not score) still finds an
    # epipolar model with more than its 15 inliers.
    noise = rng.uniform(0, 1, (600, 4)) * [640, 480, 640, 480]
    item = pair_input(noise[:, :2], noise[:, 2:])
    logits = np.full(600, np.nan)
    off = VerifyOptions(max_chance_probability=1.0)
    assert decide(FixedCamera(camera), item, logits, off) is not None
    assert decide(FixedCamera(camera), item, logits, VerifyOptions()) is None
    # A real pair with 10 % inliers (60 of 600) is far beyond chance and stays verified.
    points = np.c_[rng.uniform(-2, 2, (60, 2)), rng.uniform(6, 10, 60)]
    cam2_from_world = pycolmap.Rigid3d(
        pycolmap.Rotation3d(np.array([0.0, 0.1, 0.0])), np.array([-1.0, 0.0, 0.2])
    )
    true1 = np.array([camera.img_from_cam(p) for p in points])
    true2 = np.array([camera.img_from_cam(cam2_from_world * p) for p in points])
    item = pair_input(np.vstack([true1, noise[60:, :2]]), np.vstack([true2, noise[60:, 2:]]))
    # The network keeps the true matches and 50 outliers; the final estimate sees all 600.
    logits = np.r_[np.full(60, 3.0), np.full(50, -1.0), np.full(490, -5.0)]
    geometry = decide(FixedCamera(camera), item, logits, VerifyOptions())
    assert geometry is not None
    assert np.isin(np.arange(60), np.asarray(geometry.inlier_matches)[:, 0]).mean() > 0.9


def test_chance_probability_grows_with_matches_and_is_smaller_for_homographies():
    from scnet_sfm.two_view import chance_log10_probability

    camera = pycolmap.Camera(
        model="SIMPLE_PINHOLE", width=640, height=480, params=[600.0, 320.0, 240.0]
    )
    geometry = pycolmap.TwoViewGeometry()
    geometry.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
    geometry.inlier_matches = np.zeros((30, 2), np.uint32)
    few = chance_log10_probability(geometry, 100, camera, camera, 4.0)
    many = chance_log10_probability(geometry, 1000, camera, camera, 4.0)
    assert few < -10 < many < 0
    # 1000 random matches put about 30 inside an epipolar band: 30 is unremarkable.
    geometry.config = pycolmap.TwoViewGeometryConfiguration.PLANAR
    assert chance_log10_probability(geometry, 1000, camera, camera, 4.0) < -30


@pytest.mark.parametrize(
    ("successes", "trials", "probability"),
    [(37, 200, 0.1), (1, 5, 0.5), (5, 5, 0.3), (120, 400, 0.02), (0, 10, 0.2)],
)
def test_binomial_tail_matches_the_exact_sum(successes, trials, probability):
    from fractions import Fraction

    from scnet_sfm.two_view import binomial_tail_log10

    p = Fraction(probability)
    exact = sum(
        math.comb(trials, i) * p**i * (1 - p) ** (trials - i) for i in range(successes, trials + 1)
    )
    assert binomial_tail_log10(successes, trials, probability) == pytest.approx(
        math.log10(exact), rel=1e-9, abs=1e-12
    )


def test_binomial_tail_stays_finite_far_below_float_range_and_is_zero_beyond_the_trials():
    from scnet_sfm.two_view import binomial_tail_log10

    # P(Binomial(8000, 1e-3) >= 3000) is about 10^-6706, far below float's 10^-308.
    assert -6800 < binomial_tail_log10(3000, 8000, 1e-3) < -6600
    assert binomial_tail_log10(11, 10, 0.5) == -math.inf
    assert binomial_tail_log10(3, 10, 1.0) == 0.0


def test_hybrid_finds_the_model_a_fixed_cut_buries_in_outliers_when_the_ranking_is_right():
    from scnet_sfm.verify.decide import decide, guided_models

    camera = pycolmap.Camera(
        model="SIMPLE_PINHOLE", width=1600, height=1200, params=[1400.0, 800.0, 600.0]
    )
    rng = np.random.default_rng(5)
    points = np.c_[rng.uniform(-3, 3, (80, 2)), rng.uniform(8, 14, 80)]
    cam2_from_world = pycolmap.Rigid3d(
        pycolmap.Rotation3d(np.array([0.05, 0.2, 0.0])), np.array([-1.5, 0.1, 0.3])
    )
    true1 = np.array([camera.img_from_cam(p) for p in points])
    true2 = np.array([camera.img_from_cam(cam2_from_world * p) for p in points])
    noise = rng.uniform(0, 1, (2400, 4)) * [1600, 1200, 1600, 1200]
    item = pair_input(np.vstack([true1, noise[:, :2]]), np.vstack([true2, noise[:, 2:]]))
    # The network ranks the 80 true matches first but is unsure of 1,600 outliers: the cut
    # keeps them all (5 % inliers, hopeless for 7-point samples drawn uniformly).
    logits = np.r_[rng.uniform(0.5, 2.0, 80), rng.uniform(-1.5, 0.4, 1600), np.full(800, -6.0)]
    # guided_models: uniform samples of the cut first, then PROSAC in the network's order.
    cut_model, ranked_model = guided_models(item, logits, VerifyOptions())
    assert cut_model[1][:80].mean() < 0.5
    assert ranked_model[1][:80].mean() > 0.95
    geometry = decide(FixedCamera(camera), item, logits, VerifyOptions())
    inliers = np.asarray(geometry.inlier_matches)[:, 0]
    assert np.isin(np.arange(80), inliers).mean() > 0.95
    # Seeded: the same pair gets the same geometry again (resume, re-runs).
    again = decide(FixedCamera(camera), item, logits, VerifyOptions())
    assert np.array_equal(np.asarray(again.inlier_matches), np.asarray(geometry.inlier_matches))


def _general_pair(rng, num_true, num_outliers):
    """A 3D scene seen by two cameras: the first ``num_true`` matches true, then outliers."""
    camera = pycolmap.Camera(
        model="SIMPLE_PINHOLE", width=1600, height=1200, params=[1400.0, 800.0, 600.0]
    )
    points = np.c_[rng.uniform(-3, 3, (num_true, 2)), rng.uniform(8, 14, num_true)]
    cam2_from_world = pycolmap.Rigid3d(
        pycolmap.Rotation3d(np.array([0.05, 0.2, 0.0])), np.array([-1.5, 0.1, 0.3])
    )
    true1 = np.array([camera.img_from_cam(p) for p in points])
    true2 = np.array([camera.img_from_cam(cam2_from_world * p) for p in points])
    noise = rng.uniform(0, 1, (num_outliers, 4)) * [1600, 1200, 1600, 1200]
    item = pair_input(np.vstack([true1, noise[:, :2]]), np.vstack([true2, noise[:, 2:]]))
    return camera, item


def test_the_cut_geometry_collects_the_true_matches_the_network_was_unsure_of():
    from scnet_sfm.verify.decide import cut_geometry

    camera, item = _general_pair(np.random.default_rng(7), 140, 100)
    # The cut keeps 100 true matches and the 100 outliers; 40 true ones fall below it.
    logits = np.r_[np.full(100, 3.0), np.full(40, -5.0), np.full(100, 1.0)]
    geometry = cut_geometry(FixedCamera(camera), item, logits, VerifyOptions())
    inliers = np.asarray(geometry.inlier_matches)[:, 0]
    assert np.isin(np.arange(140), inliers).mean() > 0.95
    assert np.isin(np.arange(140, 240), inliers).mean() < 0.1


def test_a_lost_guided_estimate_falls_back_to_the_cut_geometry(monkeypatch):
    import importlib

    decide_module = importlib.import_module("scnet_sfm.verify.decide")
    camera, item = _general_pair(np.random.default_rng(8), 140, 100)
    logits = np.r_[np.full(140, 3.0), np.full(100, 1.0)]
    reader, options = FixedCamera(camera), VerifyOptions()
    kept = decide_module.estimate_pair(reader, item, logits, options)
    assert len(kept.inlier_matches) > 130
    # pycolmap's estimate near the guided model settles on another F that keeps a fifth of
    # the model's inliers (as on a plane, where many F fit): the cut's own RANSAC is tried,
    # and its geometry explains more raw matches.
    lost = decide_module.model_geometry(reader, item, *guided(item, logits, options), options)
    lost.F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # x-axis motion
    lost.inlier_matches = np.asarray(lost.inlier_matches)[:28]
    assert decide_module.explained_matches(lost, item, options).sum() < 100
    monkeypatch.setattr(decide_module, "model_geometry", lambda *args: lost)
    geometry = decide_module.estimate_pair(reader, item, logits, options)
    assert len(geometry.inlier_matches) > 130


def test_an_estimate_that_explains_the_model_skips_the_fallback(monkeypatch):
    import importlib

    decide_module = importlib.import_module("scnet_sfm.verify.decide")
    camera, item = _general_pair(np.random.default_rng(8), 140, 100)
    logits = np.r_[np.full(140, 3.0), np.full(100, 1.0)]
    reader, options = FixedCamera(camera), VerifyOptions()
    # Few inliers of its own, but its model (the right one) explains as many raw matches as the
    # guided model has inliers: the model is not lost, and pycolmap's RANSAC on the cut would
    # cost time for nothing.
    matrix, inliers = guided(item, logits, options)
    estimate = decide_module.model_geometry(reader, item, matrix, inliers, options)
    estimate.inlier_matches = np.asarray(estimate.inlier_matches)[:28]
    assert decide_module.explained_matches(estimate, item, options).sum() >= inliers.sum()
    monkeypatch.setattr(decide_module, "model_geometry", lambda *args: estimate)
    tried = []
    monkeypatch.setattr(decide_module, "cut_geometry", lambda *args: tried.append(args))
    assert decide_module.estimate_pair(reader, item, logits, options) is estimate
    assert not tried


def test_the_guided_estimate_stops_where_pycolmap_would_on_the_model(monkeypatch):
    import importlib

    decide_module = importlib.import_module("scnet_sfm.verify.decide")
    two_view = importlib.import_module("scnet_sfm.two_view")
    camera, item = _general_pair(np.random.default_rng(9), 140, 100)
    reader, options = FixedCamera(camera), VerifyOptions()
    matrix, inliers = guided(item, np.r_[np.full(140, 3.0), np.full(100, 1.0)], options)
    trials = []
    estimate = two_view.estimate_geometry

    def recording(*args):
        trials.append(args[-1].max_num_trials)
        return estimate(*args)

    # Every pycolmap estimate of model_geometry goes through two_view's estimate_geometry.
    monkeypatch.setattr(two_view, "estimate_geometry", recording)
    geometry = decide_module.model_geometry(reader, item, matrix, inliers, options)
    # Far fewer trials than the limit, and the geometry the limit gives: pycolmap holds the
    # model long before either count.
    assert trials[0] < options.geometry.max_num_trials / 10
    reach = decide_module.MODEL_REACH * options.geometry.max_error_px
    near = item.pair.matches[decide_module._sampson_below(matrix, item, reach)]
    full = estimate(camera, item.keypoints1, camera, item.keypoints2, near, options.geometry)
    assert np.array_equal(np.asarray(geometry.inlier_matches), np.asarray(full.inlier_matches))


def guided(item, logits, options):
    from scnet_sfm.verify.decide import guided_models

    return max(guided_models(item, logits, options), key=lambda model: model[1].sum())


def test_a_geometry_without_a_model_explains_exactly_its_own_inliers():
    from scnet_sfm.two_view import consistent_matches

    # COLMAP stores WATERMARK pairs (a static overlay) with inliers but no F or H.
    geometry = pycolmap.TwoViewGeometry()
    geometry.config = pycolmap.TwoViewGeometryConfiguration.WATERMARK
    geometry.inlier_matches = np.array([[0, 0], [2, 3]], np.uint32)
    points = np.zeros((4, 2))
    matches = np.array([[0, 0], [1, 1], [2, 3], [3, 2]], np.uint32)
    explained = consistent_matches(geometry, points, points, matches, 4.0)
    assert explained.tolist() == [True, False, True, False]


def test_pairs_scored_in_the_pool_get_the_geometries_of_one_thread(
    synthetic_scene, tiny_weights, tmp_path
):
    """With several threads the pool scores pairs side by side (each alone, one torch thread):
    every written geometry and every logit handed to on_pair is what one thread gives."""
    from scnet_sfm.colmap import fresh_copy

    options = VerifyOptions(weights=tiny_weights, use_graph=False, cascade=False)
    written, logits = [], []
    for threads in (1, 2):
        path = tmp_path / f"threads-{threads}.db"
        fresh_copy(synthetic_scene.database_path, path)
        seen = {}

        def on_pair(item, pair_logits, geometry, seen=seen):
            seen[item.pair.pair_id] = pair_logits.tobytes()

        run = VerifyRun(num_threads=threads, batch_size=4, progress=False, backup=False)
        verify_database(path, options, run, on_pair=on_pair)
        written.append(written_inliers(path))
        logits.append(seen)
    assert written[0] == written[1] and len(written[0]) > 0
    assert logits[0] == logits[1] and len(logits[0]) > 0


def test_logits_do_not_depend_on_torch_threads(synthetic_scene, tiny_weights):
    """The network runs on one CPU thread whatever the process set, so that another machine's
    core count cannot reorder PROSAC's near ties."""
    import torch

    from scnet_sfm.colmap import ColmapDatabase
    from scnet_sfm.inputs import PairReader
    from scnet_sfm.verify.predict import load_model, predict_logits

    model = load_model(tiny_weights, torch.device("cpu"))
    with ColmapDatabase(synthetic_scene.database_path) as db:
        reader = PairReader(db)
        inputs = [reader.read(pair) for pair in db.iter_pairs()]
    previous = torch.get_num_threads()
    try:
        runs = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            runs.append(predict_logits(model, inputs, torch.device("cpu")))
            assert torch.get_num_threads() == threads  # restored after scoring
    finally:
        torch.set_num_threads(previous)
    assert all(a.tobytes() == b.tobytes() for a, b in zip(*runs, strict=True))

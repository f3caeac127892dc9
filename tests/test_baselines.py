"""Baseline verifiers and the benchmark measurement: fresh copy, verify, evaluate, map, tabulate."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from conftest import SyntheticScene, make_synthetic_database

from scnet_sfm import baselines, colmap
from scnet_sfm import evaluate as ev
from scnet_sfm.baselines import BASELINES, MethodResult
from scnet_sfm.colmap import ColmapDatabase
from scnet_sfm.errors import ConfigError
from scnet_sfm.match import MatchingOptions
from scnet_sfm.reconstruct import ReconstructOptions
from scnet_sfm.two_view import GeometryOptions
from scnet_sfm.verify import VerifyOptions, VerifyRun

GEOMETRY = GeometryOptions()
THREADS = 1
CHANCE_PAIR = (1, 2)  # its matches are replaced by random ones


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> SyntheticScene:
    """Six images, 15 pairs of raw matches (70 % true), no geometries."""
    return make_synthetic_database(tmp_path_factory.mktemp("scene") / "raw.db")


@pytest.fixture(scope="module")
def gt(scene: SyntheticScene, tmp_path_factory: pytest.TempPathFactory) -> ev.GroundTruth:
    model = tmp_path_factory.mktemp("model")
    scene.reconstruction.write(model)
    return ev.load_ground_truth(model)


@pytest.fixture(scope="module")
def chance_db(scene: SyntheticScene, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The scene with one pair's matches replaced by a random one-to-one matching of all its
    keypoints: a geometry that only chance explains."""
    path = tmp_path_factory.mktemp("chance") / "raw.db"
    colmap.copy_database(scene.database_path, path)
    rng = np.random.default_rng(0)
    with pycolmap.Database.open(path) as database:
        counts = [database.num_keypoints_for_image(image_id) for image_id in CHANCE_PAIR]
        size = min(counts)
        matches = np.stack([rng.permutation(count)[:size] for count in counts], axis=1)
        database.delete_matches(*CHANCE_PAIR)
        database.write_matches(*CHANCE_PAIR, matches.astype(np.uint32))
    return path


def verified_copy(raw: Path, folder: Path, name: str) -> Path:
    path = folder / f"{name}.db"
    colmap.fresh_copy(raw, path)
    BASELINES[name](path, GEOMETRY, THREADS)
    return path


def geometries(path: Path) -> dict[tuple[int, int], pycolmap.TwoViewGeometry]:
    with ColmapDatabase(path) as db:
        found = {
            (p.image_id1, p.image_id2): db.geometry(p.image_id1, p.image_id2)
            for p in db.iter_pairs()
        }
    return {pair: geometry for pair, geometry in found.items() if geometry is not None}


# --------------------------------------------------------------------------- baselines


@pytest.mark.parametrize("name", list(BASELINES))
def test_every_baseline_verifies_every_true_pair_with_mostly_true_inliers(scene, tmp_path, name):
    found = geometries(verified_copy(scene.database_path, tmp_path, name))
    assert len(found) == 15
    for (image_id1, image_id2), geometry in found.items():
        pair_id = pycolmap.image_pair_to_pair_id(image_id1, image_id2)
        truth = {tuple(row) for row in scene.true_inliers[pair_id]}
        inliers = [tuple(row) for row in geometry.inlier_matches]
        assert len(inliers) >= GEOMETRY.min_num_inliers
        assert sum(row in truth for row in inliers) / len(inliers) > 0.95, (name, pair_id)
    # The raw database is never touched.
    assert geometries(scene.database_path) == {}


def test_the_chance_test_rejects_only_the_pair_that_chance_explains(chance_db, tmp_path):
    plain = geometries(verified_copy(chance_db, tmp_path, "colmap"))
    tested = geometries(verified_copy(chance_db, tmp_path, "colmap+chance"))
    assert CHANCE_PAIR in plain  # COLMAP's 15-inlier floor lets random matches through
    assert set(tested) == set(plain) - {CHANCE_PAIR}
    for pair, geometry in tested.items():  # the other pairs keep COLMAP's geometry
        assert np.array_equal(geometry.inlier_matches, plain[pair].inlier_matches)


def test_magsac_essential_is_calibrated_with_known_focal_lengths(scene, tmp_path):
    found = geometries(verified_copy(scene.database_path, tmp_path, "magsac-E"))
    calibrated = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
    assert all(geometry.config == calibrated for geometry in found.values())


def test_magsac_without_focal_lengths_writes_a_fundamental_matrix_of_the_inliers(tmp_path):
    scene = make_synthetic_database(tmp_path / "raw.db", prior_focal_length=False)
    for name in ("magsac-E", "magsac-F"):
        path = verified_copy(scene.database_path, tmp_path, name)
        with ColmapDatabase(path) as db:
            for pair in db.iter_pairs():
                geometry = db.geometry(pair.image_id1, pair.image_id2)
                assert geometry.config == pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
                x1 = db.keypoints(pair.image_id1)[geometry.inlier_matches[:, 0]]
                x2 = db.keypoints(pair.image_id2)[geometry.inlier_matches[:, 1]]
                lines = np.c_[x1, np.ones(len(x1))] @ geometry.F.T  # epipolar lines in image 2
                distances = np.abs(np.sum(lines * np.c_[x2, np.ones(len(x2))], axis=1))
                distances /= np.linalg.norm(lines[:, :2], axis=1)
                assert np.median(distances) < GEOMETRY.max_error_px, name


def test_magsac_rejects_an_unknown_model(scene, tmp_path):
    with pytest.raises(ConfigError, match="F or E"):
        baselines.magsac(scene.database_path, GEOMETRY, THREADS, model="H")


def test_baseline_verifiers_bind_every_baseline(scene, tmp_path):
    verifiers = baselines.baseline_verifiers(GEOMETRY, THREADS)
    assert list(verifiers) == ["colmap", "colmap+chance", "magsac-F", "magsac-E"]
    path = tmp_path / "bound.db"
    colmap.fresh_copy(scene.database_path, path)
    verifiers["magsac-F"](path)
    expected = geometries(verified_copy(scene.database_path, tmp_path, "magsac-F"))
    assert geometries(path).keys() == expected.keys()


# --------------------------------------------------------------------------- raw databases


def test_build_once_keeps_a_built_database_and_never_half_of_one(tmp_path):
    target = tmp_path / "raw.db"

    def fail(partial: Path) -> None:
        partial.write_text("half")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        baselines.build_once(target, fail)
    assert not target.exists()
    assert baselines.build_once(target, lambda p: p.write_text("built")) == target
    assert baselines.build_once(target, fail).read_text() == "built"  # not made again


def test_matched_copy_matches_a_copy_of_the_features_without_verifying(scene, tmp_path):
    features = tmp_path / "features.db"
    colmap.copy_database(scene.database_path, features)
    with pycolmap.Database.open(features) as database:
        database.clear_matches()
    for variant, matching in {
        "ratio": MatchingOptions(device="cpu", num_threads=THREADS),
        "mnn": MatchingOptions(mutual_nn=True, device="cpu", num_threads=THREADS),
    }.items():
        path = tmp_path / f"{variant}.db"
        baselines.matched_copy(features, path, matching)
        with colmap.open_read_only(path) as reader:
            assert len(reader.matches()) == 15 and reader.num_verified_pairs() == 0
    with colmap.open_read_only(features) as reader:
        assert reader.matches() == {}


# --------------------------------------------------------------------------- one method


def test_verify_and_evaluate_starts_from_a_fresh_copy_and_scores_it(scene, gt, tmp_path):
    copy = tmp_path / "runs" / "colmap.db"
    copy.parent.mkdir()
    copy.write_text("left by an earlier run")
    stale_cache = Path(f"{copy}{ev.PREDICTIONS_SUFFIX}")
    stale_cache.write_text("{}")
    verify = baselines.baseline_verifiers(GEOMETRY, THREADS)["colmap"]
    run = baselines.verify_and_evaluate(verify, scene.database_path, copy, gt)
    assert run.verify_seconds > 0 and run.reconstruction is None and run.map_seconds == 0
    scores = run.evaluation.pairs
    assert (scores.pairs, scores.overlap_pairs, scores.verified_pairs) == (15, 15, 15)
    assert scores.precision > 0.95 and scores.bad_pairs == 0
    assert run.evaluation.predictions_path == stale_cache and stale_cache.stat().st_size > 2
    assert geometries(scene.database_path) == {}


def test_verify_and_evaluate_maps_the_copy_beside_it(scene, gt, tmp_path):
    images = tmp_path / "images"  # the mapper only reads images for point colours
    images.mkdir()
    verify = baselines.baseline_verifiers(GEOMETRY, THREADS)["magsac-F"]
    copy = tmp_path / "runs" / "magsac-F.db"
    mapping = ReconstructOptions(num_threads=THREADS)
    run = baselines.verify_and_evaluate(
        verify, scene.database_path, copy, gt, image_dir=images, mapping=mapping
    )
    assert run.reconstruction.registered_images == run.reconstruction.gt_images == 6
    assert run.reconstruction.rotation_error_median < 1.0 and run.map_seconds > 0
    assert (tmp_path / "runs" / "magsac-F-sparse" / "0").is_dir()
    row = run.row("synthetic", "raw", "magsac-F", 0)
    assert row.reconstruction == run.reconstruction and row.pairs == run.evaluation.pairs


def test_a_method_that_verifies_nothing_gets_no_model_and_the_reason(scene, gt, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    run = baselines.verify_and_evaluate(
        lambda path: None, scene.database_path, tmp_path / "none.db", gt, image_dir=images
    )
    assert run.reconstruction is None and "no verified pairs" in run.no_model
    assert run.evaluation.pairs.verified_pairs == 0


def test_scnet_verifier_runs_verify_with_the_given_options(scene, gt, tmp_path):
    import torch

    from scnet_sfm.model import SCNet, SCNetConfig
    from scnet_sfm.model.weights import save_weights

    torch.manual_seed(0)  # untrained: the cut below lets every match through anyway
    random_weights = save_weights(SCNet(SCNetConfig.preset("tiny")), tmp_path / "w.safetensors")
    options = VerifyOptions(weights=random_weights, mode="threshold", logit_threshold=-100.0)
    run = VerifyRun(device="cpu", backup=False, progress=False)
    copy = tmp_path / "scnet.db"
    result = baselines.verify_and_evaluate(
        baselines.scnet_verifier(options, run), scene.database_path, copy, gt
    )
    # Every match passes the threshold: the network's inliers are the raw matches, so every
    # pair is verified by the estimator with about COLMAP's result.
    assert result.evaluation.pairs.verified_pairs == 15
    assert colmap.journal_path(copy).is_file()  # verify's own bookkeeping, not a baseline's
    assert not list(tmp_path.glob("scnet.db.backup*"))


# --------------------------------------------------------------------------- tables


def scores(**changes: object) -> ev.PairScores:
    base = ev.PairScores(
        pairs=28,
        overlap_pairs=28,
        verified_pairs=27,
        auc={5.0: 95.04, 10.0: 97.5, 20.0: 98.75},
        map={5.0: 100.0, 20.0: 100.0},
        precision=0.9934,
        recall=0.9731,
        mean_pair_f_score=0.98216,
        bad_pairs=2,
        median_pose_error=1.2,
    )
    return replace(base, **changes)


def model_scores() -> ev.ReconstructionScores:
    return ev.ReconstructionScores(
        registered_images=8,
        gt_images=8,
        aligned_images=8,
        centre_error_median=0.00888,
        centre_error_max=0.0115,
        rotation_error_median=0.514,
        rotation_error_max=0.9,
        mean_track_length=4.2,
        mean_reprojection_error=0.27,
        num_points3D=100,
    )


def test_table_cells_read_the_same_in_every_table():
    row = MethodResult("Herz", "mnn", "colmap", 1, 2.84, scores(), model_scores(), 4.61)
    assert baselines.table([row], ["scene", "seed", "pairs (GT overlap)", "AUC@5", "F"]) == (
        "| scene | seed | pairs (GT overlap) | AUC@5 | F |\n"
        "|---|---|---|---|---|\n"
        "| Herz | 1 | 28 (28) | 95.0 | 0.982 |"
    )
    cells = baselines.table_row(row, list(baselines.COLUMNS)).split(" | ")
    assert cells[-9:] == [
        "0.973",
        "0.982",
        "2.8",
        "8/8",
        "0.00888 / 0.0115",
        "0.51",
        "4.20",
        "0.27",
        "4.6 |",
    ]


def test_a_row_without_a_model_shows_none():
    row = MethodResult("s", "ratio", "magsac-E", 0, 1.0, scores())
    columns = ["registered", "centre err med / max", "track", "map s"]
    assert baselines.table_row(row, columns) == "| 0 | - | - | 0.0 |"


def test_an_unknown_column_is_a_config_error():
    row = MethodResult("s", "ratio", "colmap", 0, 1.0, scores())
    with pytest.raises(ConfigError, match="F1"):
        baselines.table([row], ["scene", "F1"])


def test_method_summary_averages_each_method_over_its_rows():
    rows = [
        MethodResult("a", "mnn", "colmap", 0, 1.0, scores(auc={5.0: 90.0}, bad_pairs=1)),
        MethodResult("a", "mnn", "small", 0, 1.0, scores(auc={5.0: 80.0}, bad_pairs=0)),
        MethodResult("b", "ratio", "colmap", 1, 1.0, scores(auc={5.0: 70.0}, bad_pairs=3)),
    ]
    assert baselines.method_summary(rows).splitlines()[2:] == [
        "| colmap | 80.00 | 0.982 | 4 |",
        "| small | 80.00 | 0.982 | 0 |",
    ]


def test_gap_summary_compares_each_method_with_colmap_per_matching():
    def row(scene, variant, method, seed, auc, f_score):
        pairs = scores(auc={5.0: auc}, mean_pair_f_score=f_score)
        return MethodResult(scene, variant, method, seed, 1.0, pairs)

    rows = [
        row("a", "mnn", "colmap", 0, 90.0, 0.80),
        row("a", "mnn", "small", 0, 96.0, 0.90),
        row("b", "mnn", "colmap", 0, 80.0, 0.70),
        row("b", "mnn", "small", 0, 82.0, 0.76),
        row("a", "ratio", "colmap", 0, 95.0, 0.97),
        row("a", "ratio", "small", 0, 94.5, 0.97),
    ]
    # mnn: AUC (96 + 82) / 2 - (90 + 80) / 2 = +4, F 0.83 - 0.75 = +8 points.
    assert baselines.gap_summary(rows).splitlines()[2:] == [
        "| mnn | small | +4.00 | +8.00 |",
        "| ratio | small | -0.50 | +0.00 |",
    ]


def test_replace_section_rewrites_only_between_the_markers(tmp_path):
    start, end = baselines.section_markers("benchmark_strecha")
    page = tmp_path / "benchmarks.md"
    page.write_text(f"intro\n{start}\nold\n{end}\nrest\n")
    baselines.replace_section(page, "benchmark_strecha", "| new |")
    assert page.read_text() == f"intro\n{start}\n| new |\n{end}\nrest\n"
    page.write_text("no markers\n")
    with pytest.raises(ConfigError, match="benchmark_strecha:start"):
        baselines.replace_section(page, "benchmark_strecha", "| new |")

"""The view-graph benchmark's library (scnet_sfm.graph_benchmark): labels, counts, one scene
end to end, and the per-result cache that makes a killed run resumable."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest
from conftest import NUM_IMAGES, synthesize_image_set, write_gt_json

from scnet_sfm import colmap
from scnet_sfm import evaluate as ev
from scnet_sfm import graph_benchmark as gb
from scnet_sfm.data.doppelganger import SceneOptions, StreetOptions
from scnet_sfm.errors import ConfigError
from scnet_sfm.extract import ExtractionOptions
from scnet_sfm.two_view import GeometryOptions


@pytest.mark.parametrize(
    ("name", "landmark"),
    [
        ("piazza_san_marco_06795901_3725050516.jpg", "piazza_san_marco"),
        ("st_pauls_cathedral_30776973_2635313996.jpg", "st_pauls_cathedral"),
        ("london_bridge_19481797_2295892421.jpg", "london_bridge"),
        ("images/united_states_capitol_26757027_6717084061.JPG", "united_states_capitol"),
        ("tower_2019.png", "tower"),
        ("studio_54b_12.jpg", "studio_54b"),  # "_54b" is not a digits part
        ("no_digits_here.jpg", "no_digits_here"),
    ],
)
def test_landmark_of(name: str, landmark: str) -> None:
    assert gb.landmark_of(name) == landmark


def photo_scene() -> gb.BenchScene:
    return gb.phototourism_scene(Path("photos"))


def test_photo_tourism_pairs_are_true_within_a_landmark_only() -> None:
    scene = photo_scene()
    assert scene.is_true_pair("piazza_san_marco_1_2.jpg", "piazza_san_marco_3_4.jpg")
    assert not scene.is_true_pair("piazza_san_marco_1_2.jpg", "london_bridge_3_4.jpg")
    verified = [
        ("london_bridge_1_2.jpg", "london_bridge_3_4.jpg"),
        ("london_bridge_1_2.jpg", "st_pauls_cathedral_5_6.jpg"),
        ("piazza_san_marco_1_2.jpg", "st_pauls_cathedral_5_6.jpg"),
        ("piazza_san_marco_1_2.jpg", "piazza_san_marco_7_8.jpg"),
        ("piazza_san_marco_3_2.jpg", "piazza_san_marco_7_8.jpg"),
    ]
    assert gb.count_labelled(verified, scene.is_true_pair) == gb.PairCounts(5, 2, 3)
    assert gb.count_labelled([], scene.is_true_pair) == gb.PairCounts(0, 0, 0)


def test_scene_labels_by_kind() -> None:
    strecha = gb.BenchScene("s", "strecha", Path("images"), Path("gt.json"))
    assert strecha.is_true_pair("a.png", "b.png")  # every Strecha pair is true
    rendered = gb.BenchScene(
        "r", "rendered", Path("images"), Path("gt.json"), frozenset({("a.png", "b.png")})
    )
    assert rendered.is_true_pair("b.png", "a.png")  # either order
    assert not rendered.is_true_pair("a.png", "c.png")
    with pytest.raises(ConfigError, match=r"gt\.json"):
        gb.BenchScene("s", "strecha", Path("images"))
    with pytest.raises(ConfigError, match="kind"):
        gb.BenchScene("s", "video", Path("images"), Path("gt.json"))


def prediction(image1: str, image2: str, inliers: int, correct: int) -> ev.PairPrediction:
    return ev.PairPrediction(image1, image2, 100, 50, True, inliers, correct)


def test_count_predictions_uses_the_bad_pair_rule() -> None:
    true = frozenset({("a", "b"), ("a", "c"), ("b", "c")})
    scene = gb.BenchScene("r", "rendered", Path("images"), Path("gt.json"), true)
    predictions = [
        prediction("a", "b", 40, 39),  # true, verified, right: kept
        prediction("a", "c", 40, 10),  # true pair, but its inliers are mostly wrong: wrong
        prediction("b", "c", 0, 0),  # true, not verified
        prediction("a", "d", 40, 20),  # precision exactly 0.5: not wrong, but not true
        prediction("b", "d", 30, 14),  # no overlap, precision < 0.5: wrong
    ]
    counts = gb.count_predictions(predictions, scene.is_true_pair)
    assert counts == gb.PairCounts(verified=4, wrong=2, true_kept=1)
    # The rule's threshold is evaluate's.
    assert gb.count_predictions(predictions, scene.is_true_pair, bad_precision=0.2).wrong == 0
    # Where overlap is exact (rendered scenes), a verified pair that does not overlap is
    # wrong however well its inliers fit the true epipolar geometry (a street's far views).
    strict = gb.count_predictions(predictions, scene.is_true_pair, overlap_required=True)
    assert strict == gb.PairCounts(verified=4, wrong=3, true_kept=1)


def result(method: str, counts: gb.PairCounts, **kwargs) -> gb.MethodResult:
    mappings = kwargs.pop(
        "mappings",
        (
            gb.MappingResult("incremental", 8, 8, 0.01, 0.05, 1.0),
            gb.MappingResult("global", 8, 0, seconds=1.0, failure="no model"),
        ),
    )
    values = dict(
        scene="s", kind="rendered", matching="ratio", method=method, counts=counts,
        auc5=50.0, verify_seconds=1.0, graph_seconds=None, graph_rejected=None,
        mappings=mappings,
    )  # fmt: skip
    return gb.MethodResult(**{**values, **kwargs})


def test_table_compares_with_colmap_on_the_same_raw_matches() -> None:
    rows = [
        result("colmap", gb.PairCounts(30, 20, 10)),
        result(
            "scnet+graph",
            gb.PairCounts(12, 2, 10),
            graph_seconds=0.5,
            graph_rejected=18,
            graph_reverified=1,
            graph_recovered=2,
            graph_disputed=3,
        ),
        result("colmap", gb.PairCounts(10, 0, 10), matching="mnn"),
    ]
    lines = gb.results_table(rows).splitlines()
    assert len(lines) == 2 + len(rows)
    graph = [cell.strip() for cell in lines[3].strip("|").split("|")]
    columns = dict(zip(gb.TABLE_COLUMNS, graph, strict=True))
    assert columns["wrong / COLMAP's"] == "2 / 20 (10 %)"
    assert columns["true kept / COLMAP's"] == "10 / 10 (100 %)"
    assert columns["graph cut (re-verified) + recovered"] == "18 (1) + 2"
    assert columns["graph disputed"] == "3"
    assert columns["incr. reg"] == "8/8"
    assert columns["incr. err med / max"] == "0.01 / 0.05"
    assert columns["global reg"] == "failed"
    mnn = dict(zip(gb.TABLE_COLUMNS, lines[4].strip("|").split("|"), strict=True))
    assert mnn["wrong / COLMAP's"].strip() == "0 / 0"  # no share of nothing
    assert mnn["graph disputed"].strip() == "-"  # no graph stage, or cached before
    assert gb.failures(rows) == [f"s {m} {r} global (seed 0): no model" for m, r in [
        ("ratio", "colmap"), ("ratio", "scnet+graph"), ("mnn", "colmap")]]  # fmt: skip


def test_table_sums_up_the_mapping_seeds() -> None:
    runs = (
        gb.MappingResult("incremental", 8, 8, 0.01, 0.05, 1.0, seed=0),
        gb.MappingResult("incremental", 8, 6, 0.5, 2.0, 1.0, seed=1),
        gb.MappingResult("incremental", 8, 8, 0.02, 0.04, 1.0, seed=2),
        gb.MappingResult("global", 8, 8, 0.01, 0.02, 1.0, seed=0),
        gb.MappingResult("global", 8, 0, seconds=1.0, failure="no model", seed=1),
    )
    row = result("colmap", gb.PairCounts(3, 1, 2), mappings=runs)
    cells = gb.results_table([row]).splitlines()[2].strip("|").split("|")
    columns = {k: v.strip() for k, v in zip(gb.TABLE_COLUMNS, cells, strict=True)}
    # The fewest and most images registered; the median of the medians, the worst maximum.
    assert columns["incr. reg"] == "6-8/8"
    assert columns["incr. err med / max"] == "0.02 / 2"
    assert columns["global reg"] == "0-8/8"  # a seed without a model counts as none
    assert columns["global err med / max"] == "0.01 / 0.02"
    assert row.mapping("incremental", 1).registered == 6 and row.mapping("global", 2) is None
    assert gb.short(row).endswith("incremental 6-8/8, global 0-8/8")
    failed = replace(runs[4], seed=3)
    twice = result("colmap", gb.PairCounts(3, 1, 2), mappings=(*runs, failed))
    assert gb.failures([twice]) == ["s ratio colmap global (seed 1, 3): no model"]


def test_results_survive_json_with_infinite_errors(tmp_path: Path) -> None:
    row = result(
        "colmap",
        gb.PairCounts(3, 1, 2),
        mappings=(gb.MappingResult("incremental", 8, 2, math.inf, math.inf, 1.0),),
        key="k",
    )
    path = tmp_path / "r.json"
    gb.write_cached(path, row)
    back = gb.read_cached(path, "k")
    assert back is not None and back.counts == row.counts
    assert back.mapping("incremental", 0).centre_error_median is None
    assert gb.read_cached(path, "other settings") is None
    assert gb.read_cached(path, None) == back  # a report takes any settings
    path.write_text('{"scene": ')  # a half-written file (not by write_cached) is no result
    assert gb.read_cached(path, "k") is None


def test_options_reject_unknown_names(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="method"):
        gb.BenchOptions(tmp_path, methods=("colmap", "magic"))
    with pytest.raises(ConfigError, match="mapper"):
        gb.BenchOptions(tmp_path, mappers=("sequential",))
    for seeds in ((), (1, 1)):
        with pytest.raises(ConfigError, match="mapping seeds"):
            gb.BenchOptions(tmp_path, mapping_seeds=seeds)


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory, tiny_weights: Path):
    """One small rendered scene through COLMAP and scnet-sfm with the graph stage, ratio
    matches, the incremental mapper."""
    work = tmp_path_factory.mktemp("bench-graph")
    scene = gb.rendered_scene(
        work, 3, num_threads=2, options=SceneOptions(num_views=8, image_size=(320, 240), seed=3)
    )
    options = gb.BenchOptions(
        work,
        tiny_weights,
        "cpu",
        2,
        GeometryOptions(random_seed=0),
        matchings=("ratio",),
        methods=("colmap", "scnet+graph"),
        mappers=("incremental",),
        mapping_seeds=(0,),
    )
    results = gb.run_benchmark([scene], options)
    return scene, options, results


def test_a_street_is_rendered_once_and_labelled_by_its_pairs(tmp_path: Path) -> None:
    options = StreetOptions(num_views=4, num_bays=2, image_size=(160, 120), seed=4)
    scene = gb.street_scene(tmp_path, 4, options=options)
    assert (scene.name, scene.kind) == ("street-4", "rendered")
    stored = json.loads((tmp_path / "scenes/street-4/pairs.json").read_text())
    assert scene.true_pairs == frozenset(tuple(pair) for pair in stored)
    image = scene.image_dir / "view_000.png"
    written = image.stat().st_mtime_ns
    assert gb.street_scene(tmp_path, 4, options=options) == scene
    assert image.stat().st_mtime_ns == written


def test_one_scene_end_to_end(small_run) -> None:
    scene, options, results = small_run
    assert [(r.scene, r.matching, r.method) for r in results] == [
        ("rendered-3", "ratio", "colmap"),
        ("rendered-3", "ratio", "scnet+graph"),
    ]
    colmap_row, graph_row = results
    # The counts agree with evaluate's own bad pairs and verified pairs on the same database.
    database = options.work / "runs" / "rendered-3" / "ratio" / "colmap.db"
    raw = options.work / "raw" / "rendered-3" / "ratio.db"
    scores = ev.evaluate_database(database, ev.load_ground_truth(scene.gt_path), raw_path=raw).pairs
    assert colmap_row.counts.verified == scores.verified_pairs > 0
    assert colmap_row.counts.wrong == scores.bad_pairs
    assert colmap_row.auc5 == pytest.approx(scores.auc[5.0])
    for row in results:
        assert row.counts.wrong + row.counts.true_kept <= row.counts.verified
        assert row.counts.true_kept <= len(scene.true_pairs)
        (mapping,) = row.mappings
        assert mapping.mapper == "incremental" and mapping.images == 8
        assert mapping.failure or 0 < mapping.registered <= 8
        if mapping.registered >= 3:  # a ring of cameras: coplanar centres still align
            assert math.isfinite(mapping.centre_error_median)
            assert mapping.centre_error_median <= mapping.centre_error_max
    assert colmap_row.graph_rejected is None and colmap_row.graph_seconds is None
    assert graph_row.graph_rejected is not None and graph_row.graph_seconds >= 0
    assert graph_row.graph_reverified is not None and graph_row.graph_recovered is not None
    assert gb.graph_sources(results) == [gb.GRAPH_SOURCE]  # only the graph method has one
    assert graph_row.counts.verified <= scores.pairs
    saved = json.loads((options.work / "results.json").read_text())
    assert [row["method"] for row in saved] == ["colmap", "scnet+graph"]


def test_a_rerun_only_does_what_is_missing(small_run) -> None:
    scene, options, results = small_run
    calls = []

    def counting_run(scene, matching, raw, method, options, gt):
        calls.append(method)
        return gb.run_method(scene, matching, raw, method, options, gt)

    # Everything cached: nothing runs, the same figures come back.
    assert gb.run_scene(scene, options, run=counting_run) == results
    assert calls == []
    # A kill after COLMAP's result: only the graph method runs again.
    gb.result_path(options.work, scene.name, "ratio", "scnet+graph").unlink()
    # A report of the stopped run shows what is cached and computes nothing.
    assert gb.run_scene(scene, options, run=counting_run, compute=False) == results[:1]
    assert calls == []
    again = gb.run_scene(scene, options, run=counting_run)
    assert calls == ["scnet+graph"]
    assert again[1].counts == results[1].counts  # same seeds, same decisions
    # Another mapping seed maps the verified databases again and verifies nothing.
    more = replace(options, mapping_seeds=(0, 1))
    calls.clear()
    mapped = gb.run_scene(scene, more, run=counting_run)
    assert calls == []
    assert [[(m.mapper, m.seed) for m in r.mappings] for r in mapped] == [
        [("incremental", 0), ("incremental", 1)]
    ] * 2
    assert [r.counts for r in mapped] == [r.counts for r in again]
    assert gb.run_scene(scene, more, compute=False) == mapped  # written back to the cache
    # Other settings (a RANSAC seed) make every cached result stale.
    reseeded = gb.BenchOptions(
        options.work,
        options.weights,
        "cpu",
        2,
        GeometryOptions(random_seed=1),
        matchings=("ratio",),
        methods=("colmap",),
        mappers=(),
    )
    calls.clear()
    gb.run_scene(scene, reseeded, run=counting_run)
    assert calls == ["colmap"]


def test_a_database_that_cannot_be_mapped_is_a_result(small_run) -> None:
    scene, options, _ = small_run
    raw = options.work / "raw" / "rendered-3" / "ratio.db"  # no verified pair at all
    copy = options.work / "unmappable.db"
    colmap.fresh_copy(raw, copy)
    mapping = gb.map_database(copy, scene, "global", None, 2)
    assert mapping.registered == 0 and mapping.failure


def test_the_oracle_keeps_exactly_the_true_pairs_colmap_verified(small_run) -> None:
    scene, options, results = small_run
    colmap_row = results[0]
    assert colmap_row.counts.wrong > 0  # the doppelgangers COLMAP lets through
    gt = ev.load_ground_truth(scene.gt_path)
    raw = options.work / "raw" / "rendered-3" / "ratio.db"
    oracle = gb.run_method(scene, "ratio", raw, "oracle", replace(options, mappers=()), gt)
    true_kept = colmap_row.counts.true_kept
    assert oracle.counts == gb.PairCounts(true_kept, 0, true_kept)
    # Without ground truth the labels alone decide: every verified pair called false goes
    # (labels that call two of them false: the views of this scene all overlap somewhere).
    database = options.work / "labels-oracle.db"
    colmap.fresh_copy(options.work / "runs" / "rendered-3" / "ratio" / "colmap.db", database)
    names = gb.verified_pair_names(database)
    labels = replace(scene, true_pairs=scene.true_pairs - {tuple(sorted(n)) for n in names[:2]})
    removed = gb.keep_true_pairs(database, raw, labels, None)
    assert removed == 2 == sum(not labels.is_true_pair(a, b) for a, b in names)
    assert all(labels.is_true_pair(a, b) for a, b in gb.verified_pair_names(database))


def test_pseudo_ground_truth_pairs_are_those_sharing_enough_points() -> None:
    import pycolmap

    def view(points: range) -> ev.GroundTruthView:
        return ev.GroundTruthView(pycolmap.Camera(), pycolmap.Rigid3d(), frozenset(points))

    minimum = ev.EvaluateOptions().min_overlap
    gt = ev.GroundTruth(
        {"a": view(range(100)), "b": view(range(100 - minimum, 200)), "c": view(range(115, 300))},
        (),
    )
    # a-b share exactly the minimum; a-c nothing; b-c 85 points.
    assert gb.overlapping_pairs(gt) == {("a", "b"), ("b", "c")}


def test_a_pseudo_scene_is_labelled_by_colmaps_own_model(
    tmp_path: Path, tiny_weights: Path, monkeypatch
) -> None:
    images = tmp_path / "scene" / "images"
    synthesize_image_set(images)
    options = gb.BenchOptions(
        tmp_path / "work", tiny_weights, "cpu", 2, GeometryOptions(random_seed=0),
        matchings=("ratio",), methods=("colmap",), mappers=(),
    )  # fmt: skip
    extraction = ExtractionOptions(single_camera=True, device="cpu", num_threads=2)
    scene = gb.pseudo_scene("synthetic", images, options, extraction)
    assert scene.kind == "pseudo" and scene.gt_path.is_dir()
    assert not scene.gt_path.with_name("pseudo-gt.partial").exists()
    gt = ev.load_ground_truth(scene.gt_path)
    assert len(gt.views) == NUM_IMAGES and scene.true_pairs
    for name1, name2 in scene.true_pairs:
        assert gt.shared_points(name1, name2) >= ev.EvaluateOptions().min_overlap
        assert scene.is_true_pair(name2, name1)
    # Built once: a second scene reads the model.
    monkeypatch.setattr(gb, "_build_pseudo_ground_truth", pytest.fail)
    assert gb.pseudo_scene("synthetic", images, options, extraction) == scene
    # COLMAP's verification against its own model: every pair the model calls true is kept.
    (row,) = gb.run_scene(scene, options)
    assert row.kind == "pseudo" and row.auc5 is not None
    assert row.counts.true_kept == len(scene.true_pairs)


def test_a_collection_judges_pairs_by_their_scenes() -> None:
    photos = photo_scene()
    rendered = gb.BenchScene(
        "rendered-0", "rendered", Path("r"), Path("gt.json"), frozenset({("a.png", "b.png")})
    )
    collection = gb.BenchScene("collection", "collection", Path("c"), members=(photos, rendered))
    assert collection.member_of("rendered-0__a.png") == (rendered, "a.png")
    assert collection.is_true_pair("rendered-0__b.png", "rendered-0__a.png")
    assert not collection.is_true_pair("rendered-0__a.png", "rendered-0__c.png")
    assert collection.is_true_pair("phototourism__tower_1_2.jpg", "phototourism__tower_3_4.jpg")
    # Across scenes never, even where the names alone would agree.
    assert not collection.is_true_pair("phototourism__a.png", "rendered-0__a.png")
    with pytest.raises(ConfigError, match="not an image"):
        collection.member_of("elsewhere__a.png")
    with pytest.raises(ConfigError, match="member"):
        gb.BenchScene("collection", "collection", Path("c"))
    with pytest.raises(ConfigError, match="member"):
        gb.BenchScene("s", "strecha", Path("i"), Path("gt.json"), members=(photos,))
    with pytest.raises(ConfigError, match="two or more"):
        gb.collection_scene([photos], Path("work"))


def test_a_collection_of_two_copies_of_one_scene_counts_their_pairs_wrong(
    tmp_path: Path, tiny_weights: Path
) -> None:
    # The same images under two scene names: every pair across them matches like a true pair
    # and is wrong by the collection's labels (doppelgangers that are perfect copies).
    members = []
    for name in ("first", "second"):
        images = tmp_path / name / "images"
        truth = synthesize_image_set(images)
        gt = write_gt_json(truth, tmp_path / name / "gt.json")
        members.append(gb.BenchScene(name, "strecha", images, gt))
    work = tmp_path / "work"
    scene = gb.collection_scene(members, work, num_threads=2)
    links = sorted(p.name for p in scene.image_dir.iterdir())
    assert len(links) == 2 * NUM_IMAGES and links[0].startswith("first__")
    assert (scene.image_dir / links[0]).resolve().parent == members[0].image_dir.resolve()
    options = gb.BenchOptions(
        work, tiny_weights, "cpu", 2, GeometryOptions(random_seed=0),
        matchings=("ratio",), methods=("colmap", "oracle"), mappers=("incremental",),
    )  # fmt: skip
    colmap_row, oracle_row = gb.run_scene(scene, options)
    names = gb.verified_pair_names(gb.run_database(work, "collection", "ratio", "colmap"))
    across = sum(scene.member_of(a)[0] is not scene.member_of(b)[0] for a, b in names)
    assert across > 0 and colmap_row.counts.verified == len(names)
    assert colmap_row.counts.wrong >= across
    assert 0 < colmap_row.counts.true_kept <= len(names) - across
    assert colmap_row.auc5 is None and colmap_row.mappings == ()  # a collection is not mapped
    kept = colmap_row.counts.true_kept
    assert oracle_row.counts == gb.PairCounts(kept, 0, kept)
    # Its raw databases are cached under its name: other scenes in the same work folder stop.
    assert gb.collection_scene(members, work).image_dir == scene.image_dir
    with pytest.raises(ConfigError, match="other scenes"):
        gb.collection_scene([members[0], replace(members[1], name="third")], work)


def test_a_mapping_made_under_other_mapping_settings_is_made_again(small_run, monkeypatch):
    scene, options, results = small_run
    colmap_row = results[0]
    (mapping,) = colmap_row.mappings
    assert mapping.settings == gb.MAPPING_SETTINGS
    # A cache from before the settings were recorded reads as made under other ones.
    saved = colmap_row.to_dict()
    del saved["mappings"][0]["settings"]
    stale = gb.MethodResult.from_dict(json.loads(json.dumps(saved)))
    assert stale.mappings[0].settings == ""
    calls = []
    real = gb.map_database
    monkeypatch.setattr(gb, "map_database", lambda *a, **k: calls.append(a[2]) or real(*a, **k))
    remapped = gb.map_missing(stale, scene, options, ev.load_ground_truth(scene.gt_path))
    assert calls == ["incremental"]
    assert [m.settings for m in remapped.mappings] == [gb.MAPPING_SETTINGS]
    # Current settings: nothing to do.
    calls.clear()
    assert gb.map_missing(remapped, scene, options, None) is remapped and calls == []

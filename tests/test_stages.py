"""`scnet-sfm run` / `reconstruct`: the whole chain on rendered images, stage resume, options."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import CAMERA_PARAMS, NUM_IMAGES, rrd_entities, rrd_rows, synthesize_image_set

from scnet_sfm import match, pipeline, stages
from scnet_sfm import reconstruct as reconstruct_stage
from scnet_sfm.cli import main
from scnet_sfm.colmap import open_read_only
from scnet_sfm.config import load_options
from scnet_sfm.errors import ConfigError, DatabaseError, MappingError
from scnet_sfm.extract import ExtractionOptions, extract_features
from scnet_sfm.match import MatchingOptions, match_features
from scnet_sfm.pipeline import RunOptions, run
from scnet_sfm.reconstruct import ReconstructOptions, reconstruct
from scnet_sfm.verify import VerifyOptions, VerifyRun

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "run"


@pytest.fixture(autouse=True)
def _no_rerun_analytics(monkeypatch):
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


@pytest.fixture(scope="module")
def image_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("scene") / "images"
    synthesize_image_set(folder)
    return folder


def fast_options(weights: Path, **verify) -> RunOptions:
    """Options for 2 CPU cores: CPU pycolmap, two threads, loose matching."""
    return RunOptions(
        extraction=ExtractionOptions(single_camera=True, device="cpu", num_threads=2),
        matching=MatchingOptions(mutual_nn=True, device="cpu", num_threads=2),
        verify=VerifyOptions(weights=weights, **verify),
        reconstruct=ReconstructOptions(num_threads=2),
    )


# SC-Net on the CPU, no progress bars: what every test run passes to `run`.
QUIET_CPU = {"verify_run": VerifyRun(device="cpu"), "progress": False}


@pytest.fixture(scope="module")
def finished_run(image_dir, tiny_weights, tmp_path_factory):
    """One full `run`, recorded where rerun-sdk is installed: (workspace, report, rrd or None)."""
    from scnet_sfm import viz

    workspace = tmp_path_factory.mktemp("workspace")
    rrd = workspace / "run.rrd" if importlib.util.find_spec("rerun") else None
    with viz.recording(rrd) as opened:
        report = run(
            image_dir, workspace, fast_options(tiny_weights), opened, rerun_pairs=4, **QUIET_CPU
        )
    return workspace, report, rrd


# --------------------------------------------------------------------------- end to end


def test_run_registers_every_image(finished_run):
    workspace, report, _ = finished_run
    assert report.extraction.extracted == NUM_IMAGES
    assert report.matching.matched == NUM_IMAGES * (NUM_IMAGES - 1) // 2
    assert report.verify.pairs_verified > 0
    (model,) = report.reconstruct.models
    assert model.registered_images == NUM_IMAGES
    assert model.points > 100
    assert model.mean_reprojection_error < 2.0
    assert reconstruct_stage.model_dirs(workspace / pipeline.SPARSE_DIR) == [
        workspace / "sparse" / "0"
    ]
    assert pycolmap.Reconstruction(workspace / "sparse" / "0").num_reg_images() == NUM_IMAGES
    assert "6 of 6 images registered" in report.summary()


def test_run_recording_holds_pairs_matches_cameras_points(finished_run):
    _, report, rrd = finished_run
    if rrd is None:
        pytest.skip("rerun-sdk needs Python >= 3.11")
    entities = rrd_entities(rrd)
    assert "LineStrips2D:strips" in entities["/verify/pair/inliers"]
    assert "LineStrips2D:strips" in entities["/verify/pair/rejected"]
    assert "BarChart:values" in entities["/verify/scores/pair"]
    media_types = rrd_rows(rrd, "/verify/pair/image", "EncodedImage:media_type")
    assert media_types == [["image/jpeg"]] * 4  # 15 pairs, at most 4 logged: every 4th
    cameras = [e for e in entities if e.startswith("/reconstruction/0/cameras/")]
    pinholes = [e for e in cameras if "Pinhole:image_from_camera" in entities[e]]
    poses = [e for e in cameras if "Transform3D:translation" in entities[e]]
    assert len(pinholes) == len(poses) == NUM_IMAGES
    assert all("EncodedImage:blob" in entities[f"{e}/image"] for e in pinholes)
    points = rrd_rows(rrd, "/reconstruction/0/points", "Points3D:positions")
    assert sum(len(step) for step in points) == report.reconstruct.models[0].points
    # Images are compressed: no raw image archetype anywhere.
    assert not any("Image:buffer" in columns for columns in entities.values())


def test_second_run_does_no_extraction_or_matching(
    finished_run, image_dir, tiny_weights, monkeypatch
):
    workspace, first, _ = finished_run

    def forbidden(*args, **kwargs):
        raise AssertionError("a finished stage ran again")

    for name in ("extract_features", "match_exhaustive", "match_sequential"):
        monkeypatch.setattr(pycolmap, name, forbidden)
    monkeypatch.setattr(match, "_MATCH_FUNCTIONS", dict.fromkeys(match.MATCHERS, forbidden))
    monkeypatch.setattr(reconstruct_stage, "_map", forbidden)
    report = run(image_dir, workspace, fast_options(tiny_weights), **QUIET_CPU)
    assert report.extraction.extracted == 0
    assert report.extraction.skipped == NUM_IMAGES
    assert report.matching.matched == 0
    assert report.verify.pairs_skipped == report.verify.pairs_total > 0
    assert report.reconstruct.skipped
    (kept,), (mapped,) = report.reconstruct.models, first.reconstruct.models
    assert (kept.path, kept.registered_images, kept.points) == (
        mapped.path,
        mapped.registered_images,
        mapped.points,
    )
    assert kept.mean_reprojection_error == pytest.approx(mapped.mean_reprojection_error)


def test_run_cli_resumes_and_prints_json(finished_run, image_dir, tiny_weights):
    workspace, _, _ = finished_run
    args = ["run", image_dir, workspace, "--weights", tiny_weights, "--device", "cpu", "--json"]
    # The settings fast_options gave (device and threads are not settings).
    args += ["--single-camera", "--mutual-nn"]
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["extraction"]["extracted"] == 0
    assert summary["matching"]["matched"] == 0
    assert summary["reconstruct"]["skipped"]
    assert summary["reconstruct"]["models"][0]["registered_images"] == NUM_IMAGES


def copy_workspace(finished_run, tmp_path) -> Path:
    workspace = tmp_path / "workspace"
    shutil.copytree(finished_run[0], workspace)
    return workspace


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"extraction": {"max_image_size": 400}}, "extraction.max_image_size was 3200, now 400"),
        ({"matching": {"mutual_nn": False}}, "matching.mutual_nn was True, now False"),
        ({"verify": {"mode": "threshold"}}, "verify.mode was 'hybrid', now 'threshold'"),
        ({"reconstruct": {"random_seed": 3}}, "reconstruct.random_seed was 0, now 3"),
    ],
    ids=["extraction", "matching", "verify", "reconstruct"],
)
def test_run_refuses_a_workspace_made_with_other_settings(
    finished_run, image_dir, tiny_weights, tmp_path, change, named
):
    workspace = copy_workspace(finished_run, tmp_path)
    before = (workspace / pipeline.DATABASE_NAME).read_bytes()
    base = fast_options(tiny_weights)
    ((stage, values),) = change.items()
    options = replace(base, **{stage: replace(getattr(base, stage), **values)})
    with pytest.raises(MappingError, match=re.escape(f"{named}; pass --overwrite to redo {stage}")):
        run(image_dir, workspace, options, **QUIET_CPU)
    assert (workspace / pipeline.DATABASE_NAME).read_bytes() == before


def test_run_refuses_other_images_with_the_same_names(
    finished_run, image_dir, tiny_weights, tmp_path
):
    workspace = copy_workspace(finished_run, tmp_path)
    other = tmp_path / "other"
    shutil.copytree(image_dir, other)
    first = sorted(other.iterdir())[0]
    cv2.imwrite(str(first), cv2.imread(str(first)), [cv2.IMWRITE_PNG_COMPRESSION, 0])
    result = CliRunner().invoke(
        main,
        [str(a) for a in ["run", other, workspace, "--weights", tiny_weights, "--device", "cpu"]]
        + ["--single-camera", "--mutual-nn"],
    )
    assert result.exit_code == 1
    assert f"image {first.name} changed" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_added_images_are_no_change_and_gone_ones_are(image_dir, tiny_weights):
    options, names = fast_options(tiny_weights), sorted(p.name for p in image_dir.iterdir())
    fewer = pipeline.workspace_settings(options, image_dir, names[:-1])
    every = pipeline.workspace_settings(options, image_dir, names)
    assert pipeline.first_change(fewer, every) == (None, None)
    assert pipeline.first_change(every, fewer) == (
        "extraction",
        f"image {names[-1]} is gone from the image folder",
    )
    assert pipeline.first_change(
        every,
        pipeline.workspace_settings(
            replace(options, matching=replace(options.matching, device="cuda", num_threads=7)),
            image_dir,
            names,
        ),
    ) == (None, None)  # device and threads do not change results


def test_a_workspace_without_a_settings_record_is_refused(
    finished_run, image_dir, tiny_weights, tmp_path
):
    workspace = copy_workspace(finished_run, tmp_path)
    (workspace / pipeline.SETTINGS_NAME).unlink()
    with pytest.raises(MappingError, match=r"no run\.json record"):
        run(image_dir, workspace, fast_options(tiny_weights), **QUIET_CPU)


def test_overwrite_redoes_matching_whose_settings_changed(
    finished_run, image_dir, tiny_weights, tmp_path
):
    workspace = copy_workspace(finished_run, tmp_path)
    base = fast_options(tiny_weights)
    with open_read_only(workspace / pipeline.DATABASE_NAME) as reader:
        loose = sum(len(m) for m in reader.matches().values())
    ratio = replace(base, matching=replace(base.matching, mutual_nn=False))
    report = run(image_dir, workspace, ratio, overwrite=True, **QUIET_CPU)
    assert report.redone == "matching"
    assert report.extraction.extracted == 0
    assert report.matching.matched == NUM_IMAGES * (NUM_IMAGES - 1) // 2
    assert report.verify.pairs_skipped == 0 and not report.reconstruct.skipped
    with open_read_only(workspace / pipeline.DATABASE_NAME) as reader:
        assert sum(len(m) for m in reader.matches().values()) < loose  # the ratio test's
    # Now the workspace is the ratio test's: the same settings resume, the old ones stop.
    assert run(image_dir, workspace, ratio, **QUIET_CPU).reconstruct.skipped
    with pytest.raises(MappingError, match=r"matching\.mutual_nn"):
        run(image_dir, workspace, base, **QUIET_CPU)


def test_overwrite_redoes_extraction_whose_settings_changed(
    finished_run, image_dir, tiny_weights, tmp_path
):
    workspace = copy_workspace(finished_run, tmp_path)
    base = fast_options(tiny_weights)
    pinhole = replace(base, extraction=replace(base.extraction, camera_model="PINHOLE"))
    report = run(image_dir, workspace, pinhole, overwrite=True, **QUIET_CPU)
    assert report.redone == "extraction"
    assert report.extraction.extracted == NUM_IMAGES
    assert report.matching.matched == NUM_IMAGES * (NUM_IMAGES - 1) // 2
    with open_read_only(workspace / pipeline.DATABASE_NAME) as reader:
        (camera,) = reader.cameras().values()
    assert camera.model == pycolmap.CameraModelId.PINHOLE
    assert report.reconstruct.models[0].registered_images == NUM_IMAGES


def test_a_resumed_run_keeps_the_first_recording(finished_run, image_dir, tiny_weights, tmp_path):
    if finished_run[2] is None:
        pytest.skip("rerun-sdk needs Python >= 3.11")
    workspace = copy_workspace(finished_run, tmp_path)
    first = (workspace / "run.rrd").read_bytes()
    args = ["run", image_dir, workspace, "--weights", tiny_weights, "--device", "cpu", "--quiet"]
    args += ["--single-camera", "--mutual-nn", "--rerun", workspace / "run.rrd"]
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    assert (workspace / "run.rrd").read_bytes() == first
    assert f"recording to {workspace / 'run.1.rrd'}" in result.stderr
    assert "/reconstruction/0/points" in rrd_entities(workspace / "run.1.rrd")


def test_reconstruct_cli_global_mapper(finished_run, image_dir, tmp_path):
    workspace, _, _ = finished_run
    database = workspace / pipeline.DATABASE_NAME
    args = ["reconstruct", database, image_dir, tmp_path / "global", "--mapper", "global"]
    result = CliRunner().invoke(main, [str(a) for a in [*args, "--num-threads", 2, "--quiet"]])
    assert result.exit_code == 0, result.output
    assert "registered (global" in result.output
    assert pycolmap.Reconstruction(tmp_path / "global" / "0").num_reg_images() >= 3


@pytest.mark.parametrize(
    ("mapper", "hint"),
    [("incremental", "too few verified pairs"), ("global", "try another --seed")],
)
def test_a_mapper_without_a_model_says_what_to_try(
    finished_run, image_dir, tmp_path, monkeypatch, mapper, hint
):
    workspace, _, _ = finished_run
    monkeypatch.setattr(reconstruct_stage, "_map", lambda *args: {})  # the mapper made none
    options = ReconstructOptions(mapper=mapper, num_threads=2)
    with pytest.raises(MappingError, match=f"no model could be built from .*{hint}"):
        reconstruct(workspace / pipeline.DATABASE_NAME, image_dir, tmp_path / "m", options)


def test_reconstruct_keeps_existing_models_unless_overwrite(finished_run, image_dir, tmp_path):
    workspace, _, _ = finished_run
    output = tmp_path / "sparse"
    shutil.copytree(workspace / "sparse", output)
    (output / "notes.txt").write_text("kept")
    database = workspace / pipeline.DATABASE_NAME
    options = ReconstructOptions(num_threads=2)
    assert reconstruct(database, image_dir, output, options, progress=False).skipped
    report = reconstruct(database, image_dir, output, options, overwrite=True, progress=False)
    assert not report.skipped
    assert report.models[0].registered_images == NUM_IMAGES
    assert (output / "notes.txt").read_text() == "kept"  # only numbered models are replaced


# --------------------------------------------------------------------------- stages


def test_extraction_and_matching_resume_for_added_images(image_dir, tmp_path, capfd):
    names = sorted(p.name for p in image_dir.iterdir())
    images = tmp_path / "images"
    images.mkdir()
    for name in names[:-1]:
        shutil.copy(image_dir / name, images / name)
    database = tmp_path / "database.db"
    known = ExtractionOptions(
        single_camera=True, camera_params=CAMERA_PARAMS, device="cpu", num_threads=2
    )
    matching = MatchingOptions(device="cpu", num_threads=2)
    assert extract_features(database, images, known, progress=False).extracted == 5
    assert match_features(database, matching, progress=False).matched == 10
    shutil.copy(image_dir / names[-1], images / names[-1])
    capfd.readouterr()
    report = extract_features(database, images, known)
    assert (report.extracted, report.skipped) == (1, 5)
    assert match_features(database, matching).matched == 5  # the new image's
    shown = capfd.readouterr().err
    assert "extract: 100%" in shown and "1/1" in shown  # a progress bar
    assert "matching 5 image pairs (exhaustive)" in shown and "matched 5 pairs in" in shown
    assert match_features(database, matching, progress=False).matched == 0
    with open_read_only(database) as reader:
        (camera,) = reader.cameras().values()
        assert len(reader.images()) == NUM_IMAGES
        assert reader.num_verified_pairs() == 0  # SC-Net verifies, not pycolmap
    assert camera.has_prior_focal_length
    np.testing.assert_allclose(camera.params, CAMERA_PARAMS)


def test_sequential_matching_matches_planned_pairs_only(image_dir, tmp_path):
    database = tmp_path / "database.db"
    extract_features(database, image_dir, ExtractionOptions(device="cpu"), progress=False)
    sequential = MatchingOptions(
        method="sequential", overlap=1, quadratic_overlap=False, device="cpu", num_threads=2
    )
    assert match_features(database, sequential, progress=False).matched == NUM_IMAGES - 1
    assert match_features(database, sequential, progress=False).matched == 0
    with open_read_only(database) as reader:
        assert len(reader.attempted_pair_ids()) == NUM_IMAGES - 1


def test_quiet_hides_colmap_and_ceres_warnings(capfd):
    with stages.quiet_colmap(quiet=True):
        pycolmap.logging.warning("hidden warning")
    with stages.quiet_colmap():
        pycolmap.logging.warning("shown warning")
    shown = capfd.readouterr().err
    assert "shown warning" in shown and "hidden warning" not in shown


def test_reconstruct_refuses_unverified_database_and_missing_images(image_dir, tmp_path):
    database = tmp_path / "database.db"
    extract_features(database, image_dir, ExtractionOptions(device="cpu"), progress=False)
    match_features(database, MatchingOptions(device="cpu", num_threads=2), progress=False)
    with pytest.raises(DatabaseError, match="no verified pairs"):
        reconstruct(database, image_dir, tmp_path / "sparse")
    with pytest.raises(MappingError, match="image folder not found"):
        reconstruct(database, tmp_path / "missing", tmp_path / "sparse")
    result = CliRunner().invoke(main, ["reconstruct", str(database), str(image_dir), "out"])
    assert result.exit_code == 1
    assert result.output.count("\n") == 1 and "no verified pairs" in result.output


def test_run_refuses_empty_image_folder_before_making_a_workspace(tmp_path, tiny_weights):
    (tmp_path / "images").mkdir()
    with pytest.raises(MappingError, match="no images"):
        run(tmp_path / "images", tmp_path / "workspace", fast_options(tiny_weights), **QUIET_CPU)
    assert not (tmp_path / "workspace").exists()


# --------------------------------------------------------------------------- options


@pytest.mark.parametrize("preset", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.stem)
def test_presets_load_by_name_and_by_path(preset):
    by_name = load_options(RunOptions, "run", preset.stem)
    assert isinstance(by_name, RunOptions)
    assert load_options(RunOptions, "run", preset) == by_name


def test_unknown_preset_names_the_known_ones():
    with pytest.raises(ConfigError, match=r"no run preset named 'lose'; known: .*loose"):
        load_options(RunOptions, "run", "lose")


def test_flags_override_set_overrides_which_override_presets():
    options = load_options(
        RunOptions,
        "run",
        "sequential",
        ["matching.overlap=5", "reconstruct.mapper=global"],
        {"matching.overlap": 3, "matching.mutual_nn": None, "verify.geometry.min_num_inliers": 30},
    )
    assert options.reconstruct.mapper == "global"
    assert options.matching.method == "sequential"
    assert options.matching.overlap == 3
    assert options.matching.mutual_nn  # the preset's value: the flag was not given
    assert options.verify.geometry.min_num_inliers == 30
    assert options.extraction.single_camera


def test_matching_options_map_to_pycolmap():
    loose = MatchingOptions(mutual_nn=True).matching_options()
    assert loose.sift.max_ratio == 1.0 and loose.sift.cross_check
    assert loose.skip_geometric_verification
    assert MatchingOptions().matching_options().sift.max_ratio == pytest.approx(0.8)
    sequential = MatchingOptions(method="sequential", overlap=4).pairing_options()
    assert isinstance(sequential, pycolmap.SequentialPairingOptions) and sequential.overlap == 4


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"extraction.camera_model": "PINHOLEX"}, "unknown camera model"),
        ({"extraction.camera_params": "1,2"}, "takes 4 camera parameters"),
        ({"extraction.camera_params": "a,b,c,d"}, "must be numbers"),
        ({"matching.method": "vocabtree"}, "matching method"),
        ({"matching.max_ratio": 1.5}, "max_ratio"),
        ({"reconstruct.mapper": "hierarchical"}, "mapper"),
        ({"verify.dry_run": True}, "unknown VerifyOptions key"),
        ({"matching.colour": 1}, "unknown MatchingOptions key"),
    ],
)
def test_invalid_options_are_config_errors(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_options(RunOptions, "run", None, (), overrides)


def test_cuda_without_a_cuda_pycolmap_is_a_clear_error(image_dir, tmp_path, monkeypatch):
    monkeypatch.setattr(pycolmap, "has_cuda", False)
    with pytest.raises(MappingError, match="built without CUDA"):
        extract_features(tmp_path / "database.db", image_dir, ExtractionOptions(device="cuda"))


def test_camera_params_accept_a_comma_separated_string():
    options = ExtractionOptions(camera_params="1500, 320,240,0")
    assert options.camera_params == CAMERA_PARAMS
    assert options.reader_options().camera_params == "1500.0,320.0,240.0,0.0"


def test_the_registration_bar_counts_the_model_being_built() -> None:
    bar = stages.progress_bar(6, True, "register", "image")
    on_initial_pair, on_next_image = reconstruct_stage.registration_callbacks(bar)
    on_initial_pair()
    for _ in range(3):
        on_next_image()
    assert bar.n == 5
    # The mapper discards that model and starts another on the images left over: the count
    # starts again rather than running past the images there are.
    on_initial_pair()
    on_next_image()
    assert (bar.n, bar.total) == (3, 6)
    bar.close()


def test_a_later_model_is_kept_from_min_model_size_images(tmp_path: Path) -> None:
    # Two unrelated scenes in one database (12 and 4 images): the incremental mapper's own
    # minimum of 10 images drops the second model; min_model_size=3 keeps it.
    database = tmp_path / "database.db"
    for num_images, seed in ((12, 0), (4, 1)):
        pycolmap.set_random_seed(seed)
        options = pycolmap.SyntheticDatasetOptions()
        options.num_rigs, options.num_cameras_per_rig = 1, 1
        options.num_frames_per_rig, options.num_points3D = num_images, 200
        with pycolmap.Database.open(database) as writer:
            pycolmap.synthesize_dataset(options, writer)
    sizes = {}
    for minimum in (None, 3):
        output = tmp_path / f"sparse-{minimum}"
        mapping = ReconstructOptions(min_model_size=minimum, num_threads=2)
        report = reconstruct(database, tmp_path, output, mapping, progress=False)
        sizes[minimum] = sorted(model.registered_images for model in report.models)
    assert sizes == {None: [12], 3: [4, 12]}
    assert (
        ReconstructOptions(min_model_size=3, mapper="global").global_options().min_model_size == 3
    )
    with pytest.raises(ConfigError, match="min_model_size"):
        ReconstructOptions(min_model_size=1)

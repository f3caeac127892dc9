"""rerun recordings of verified pairs (sampled, with or without images) and of sparse models."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import rrd_chunks, rrd_entities, rrd_rows

from scnet_sfm import viz
from scnet_sfm.cli import main
from scnet_sfm.verify import VerifyOptions, VerifyRun, verify_database

pytest.importorskip("rerun")  # rerun-sdk needs Python >= 3.11


@pytest.fixture(autouse=True)
def _no_rerun_analytics(monkeypatch):
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


def timeline(path, entity: str, name: str) -> list[int]:
    """The sorted times on timeline ``name`` at which ``entity`` was logged."""
    times = []
    for chunk in rrd_chunks(path):
        if chunk.entity_path == entity and name in chunk.timeline_names:
            times.extend(chunk.to_record_batch().column(name).to_pylist())
    return sorted(times)


def decode_jpeg(blob) -> np.ndarray:
    import cv2

    data = np.asarray(blob, dtype=np.uint8)
    assert bytes(data[:2]) == b"\xff\xd8"  # a JPEG, not a raw array
    return cv2.imdecode(data, cv2.IMREAD_COLOR)


@pytest.fixture
def scene_with_images(make_scene, tmp_path):
    """A synthetic raw-match database and rendered images of its scene."""
    scene = make_scene(num_cameras=1, images_per_camera=4, num_points3D=200)
    images = tmp_path / "images"
    images.mkdir()
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), scene.reconstruction, images)
    return scene, images


def verify_with_recording(scene, weights, rrd, images=None, cascade=False, **logger_options):
    """A dry run logged to ``rrd``; by default every pair through the network (scores)."""
    options = VerifyOptions(weights=weights, cascade=cascade)
    run = VerifyRun(device="cpu", dry_run=True, progress=False)
    with viz.recording(rrd) as opened:
        logger = viz.PairLogger(opened, scene.database_path, images, **logger_options)
        verify_database(scene.database_path, options, run, on_pair=logger)
        logger.finish()
    return logger


# --------------------------------------------------------------------------- verification


def test_pairs_are_logged_with_images_matches_scores(scene_with_images, tiny_weights, tmp_path):
    scene, images = scene_with_images
    rrd = tmp_path / "verify.rrd"
    logger = verify_with_recording(scene, tiny_weights, rrd, images)
    assert logger.seen == logger.logged == 6  # 4 images: 6 pairs, all below the cap
    found = rrd_entities(rrd)
    for entity, column in [
        ("/verify/pair/image", "EncodedImage:blob"),
        ("/verify/pair/frames", "Boxes2D:half_sizes"),
        ("/verify/pair/keypoints", "Points2D:labels"),
        ("/verify/pair/inliers", "LineStrips2D:strips"),
        ("/verify/pair/rejected", "LineStrips2D:labels"),
        ("/verify/scores/pair", "BarChart:values"),
        ("/verify/scores/all", "BarChart:values"),
        ("/verify/info", "TextDocument:text"),
    ]:
        assert column in found[entity], entity
    picture = decode_jpeg(rrd_rows(rrd, "/verify/pair/image", "EncodedImage:blob")[0][0])
    camera = next(iter(scene.reconstruction.cameras.values()))
    assert picture.shape == (camera.height, 2 * camera.width, 3)  # side by side, 1024 px max
    with pycolmap.Database.open(scene.database_path) as database:
        counts = sorted(database.read_num_matches()[1])
    keypoints = rrd_rows(rrd, "/verify/pair/keypoints", "Points2D:positions")
    assert sorted(len(ends) // 2 for ends in keypoints) == counts  # both ends of every match
    labels = rrd_rows(rrd, "/verify/pair/keypoints", "Points2D:labels")[0]
    assert len(labels) == len(keypoints[0]) and all(np.isfinite(float(x)) for x in labels)
    inliers = rrd_rows(rrd, "/verify/pair/inliers", "LineStrips2D:strips")
    rejected = rrd_rows(rrd, "/verify/pair/rejected", "LineStrips2D:strips")
    assert sum(len(strips) for strips in inliers) > sum(len(strips) for strips in rejected)
    # The final histogram counts every scored match.
    (histogram,) = rrd_rows(rrd, "/verify/scores/all", "BarChart:values")[-1]
    assert sum(histogram["buffer"]) == sum(counts)


def test_pairs_decided_without_the_network_are_logged_without_scores(
    scene_with_images, tiny_weights, tmp_path
):
    scene, images = scene_with_images
    rrd = tmp_path / "verify.rrd"
    logger = verify_with_recording(scene, tiny_weights, rrd, images, cascade=True)
    assert logger.seen == logger.logged == 6  # every pair, whoever decided it
    texts = [row[0] for row in rrd_rows(rrd, "/verify/info", "TextDocument:text")]
    cascaded = sum("decided without the network" in text for text in texts)
    assert cascaded > 0
    labels = rrd_rows(rrd, "/verify/pair/keypoints", "Points2D:labels")
    assert sum(all(x == "no score" for x in pair) for pair in labels) == cascaded
    # The histogram counts the matches the network scored, none of the cascade's.
    with pycolmap.Database.open(scene.database_path) as database:
        counts = dict(zip(*database.read_num_matches(), strict=True))
    (histogram,) = rrd_rows(rrd, "/verify/scores/all", "BarChart:values")[-1]
    assert sum(histogram["buffer"]) < sum(counts.values())


def test_lines_are_capped_per_pair_keypoints_are_not(scene_with_images, tiny_weights, tmp_path):
    scene, images = scene_with_images
    rrd = tmp_path / "verify.rrd"
    verify_with_recording(scene, tiny_weights, rrd, images, max_lines=10)
    for entity in ("/verify/pair/inliers", "/verify/pair/rejected"):
        assert max(len(strips) for strips in rrd_rows(rrd, entity, "LineStrips2D:strips")) <= 10
    keypoints = rrd_rows(rrd, "/verify/pair/keypoints", "Points2D:positions")
    assert min(len(ends) for ends in keypoints) > 2 * 10


def test_large_databases_log_a_bounded_deterministic_sample(make_scene, tiny_weights, tmp_path):
    scene = make_scene(num_cameras=2, images_per_camera=4, num_points3D=150)  # 28 pairs
    logger = verify_with_recording(scene, tiny_weights, tmp_path / "a.rrd", max_pairs=5)
    assert logger.seen == 28
    assert logger.stride == 6 and logger.logged == 5  # pairs 0, 6, 12, 18, 24
    assert timeline(tmp_path / "a.rrd", "/verify/pair/inliers", "pair") == [0, 6, 12, 18, 24]
    none = verify_with_recording(scene, tiny_weights, tmp_path / "b.rrd", max_pairs=0)
    assert none.logged == 0
    found = rrd_entities(tmp_path / "b.rrd")
    assert "/verify/pair/inliers" not in found and "/verify/scores/all" in found


def test_without_images_matches_are_drawn_over_outlines(synthetic_scene, tiny_weights, tmp_path):
    rrd = tmp_path / "verify.rrd"
    verify_with_recording(synthetic_scene, tiny_weights, rrd, images=None, max_pairs=3)
    found = rrd_entities(rrd)
    assert "/verify/pair/image" not in found
    assert "Boxes2D:half_sizes" in found["/verify/pair/frames"]
    assert "LineStrips2D:strips" in found["/verify/pair/inliers"]


def test_a_missing_image_leaves_its_half_black(scene_with_images, tiny_weights, tmp_path):
    scene, images = scene_with_images
    missing = sorted(images.iterdir())[1:]
    for path in missing:
        path.unlink()
    rrd = tmp_path / "verify.rrd"
    verify_with_recording(scene, tiny_weights, rrd, images, max_pairs=1)
    picture = decode_jpeg(rrd_rows(rrd, "/verify/pair/image", "EncodedImage:blob")[0][0])
    half = picture.shape[1] // 2
    assert picture[:, :half].max() > 100  # the first pair's first image is there
    assert picture[:, half:].max() < 20  # its second one is not


def test_verify_cli_writes_a_recording(scene_with_images, tiny_weights, tmp_path):
    scene, images = scene_with_images
    rrd = tmp_path / "cli.rrd"
    args = ["verify", scene.database_path, "--weights", tiny_weights, "--device", "cpu"]
    args += ["--no-backup", "--quiet", "--rerun", rrd, "--images", images, "--rerun-pairs", 2]
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    assert len(rrd_rows(rrd, "/verify/pair/image", "EncodedImage:media_type")) == 2


def test_inlier_mask_finds_geometry_inliers():
    matches = np.array([[0, 1], [2, 3], [4, 5], [6, 7]], dtype=np.uint32)
    geometry = pycolmap.TwoViewGeometry()
    geometry.inlier_matches = np.array([[4, 5], [0, 1]], dtype=np.uint32)
    assert viz.inlier_mask(matches, geometry).tolist() == [True, False, True, False]
    assert not viz.inlier_mask(matches, None).any()


def test_logit_histogram_clips_into_end_bins():
    counts = viz.logit_histogram(np.array([-100.0, -10.0, 0.1, 9.99, 100.0]))
    assert counts.sum() == 5
    assert counts[0] == 2 and counts[-1] == 2


# --------------------------------------------------------------------------- reconstruction


def test_reconstruction_is_logged_in_registration_order(scene_with_images, tmp_path):
    scene, images = scene_with_images
    reconstruction = scene.reconstruction
    rrd = tmp_path / "model.rrd"
    with viz.recording(rrd) as opened:
        viz.log_reconstruction(opened, reconstruction, images, name="0", max_image_side=256)
    found = rrd_entities(rrd)
    cameras = sorted(
        e for e in found if e.startswith("/reconstruction/0/cameras/") and not e.endswith("/image")
    )
    assert len(cameras) == reconstruction.num_reg_images()
    for camera in cameras:
        assert {"Pinhole:image_from_camera", "Transform3D:quaternion"} <= found[camera]
        assert "EncodedImage:blob" in found[f"{camera}/image"]
    (resolution,) = rrd_rows(rrd, cameras[0], "Pinhole:resolution")[0]
    assert max(resolution) == 256
    points = rrd_rows(rrd, "/reconstruction/0/points", "Points3D:positions")
    assert sum(len(step) for step in points) == reconstruction.num_points3D()
    steps = [timeline(rrd, camera, "registration")[0] for camera in cameras]
    assert sorted(steps) == list(range(reconstruction.num_reg_images()))


# --------------------------------------------------------------------------- recording


def test_no_recording_asked_for_yields_none():
    with viz.recording(None) as opened:
        assert opened is None
    with viz.pair_logger(None, "unused.db") as logger:
        assert logger is None


def test_spawn_without_display(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(viz.sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(viz.VizError, match="needs a display"), viz.recording(None, spawn=True):
        pass
    with viz.recording(tmp_path / "only-file.rrd", spawn=True) as opened:
        assert opened is not None
    assert "no display" in capsys.readouterr().err
    assert (tmp_path / "only-file.rrd").stat().st_size > 0


def test_an_existing_recording_is_kept_and_the_new_one_numbered(tmp_path, capsys):
    rrd = tmp_path / "run.rrd"
    for text in ("first", "second", "third"):
        with viz.recording(rrd) as opened:
            opened.stream.log("note", viz._import_rerun().TextDocument(text))
    assert rrd_rows(rrd, "/note", "TextDocument:text") == [["first"]]
    assert rrd_rows(tmp_path / "run.1.rrd", "/note", "TextDocument:text") == [["second"]]
    assert opened.path == tmp_path / "run.2.rrd"
    assert f"recording to {tmp_path / 'run.1.rrd'}" in capsys.readouterr().err


def test_a_folder_as_recording_is_one_line(synthetic_scene, tiny_weights, tmp_path):
    args = ["verify", synthetic_scene.database_path, "--weights", tiny_weights, "--rerun", tmp_path]
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == 1
    assert "must be a file" in result.output and "is a folder" in result.output
    assert len(result.output.strip().splitlines()) == 1

"""Shared fixtures: small synthetic COLMAP databases made with pycolmap's synthesizer."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from scnet_sfm.epipolar import rotation_from_axis_angle


@dataclass(frozen=True)
class SyntheticScene:
    """A raw-match COLMAP database and the truth it was made from.

    Attributes:
        database_path: database with cameras, images, keypoints and matches; no geometries.
        reconstruction: the true cameras, poses and 3D points.
        true_inliers: pair id -> (I, 2) uint32 matches that are projections of one 3D point.
    """

    database_path: Path
    reconstruction: pycolmap.Reconstruction
    true_inliers: dict[int, np.ndarray]


def make_synthetic_database(
    path: Path,
    *,
    num_cameras: int = 2,
    images_per_camera: int = 3,
    num_points3D: int = 300,
    inlier_match_ratio: float = 0.7,
    prior_focal_length: bool = True,
    noise_px: float = 0.5,
    seed: int = 0,
) -> SyntheticScene:
    """Write a synthetic database of exhaustive matches to ``path`` and return it with its truth.

    The true two-view geometries that pycolmap writes are read as the true inlier sets and then
    cleared, so the database looks like COLMAP's after matching without verification.
    """
    pycolmap.set_random_seed(seed)  # the synthesizer draws from pycolmap's global generator
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = num_cameras
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = images_per_camera
    options.num_points3D = num_points3D
    options.inlier_match_ratio = inlier_match_ratio
    options.camera_has_prior_focal_length = prior_focal_length
    options.match_config = pycolmap.SyntheticDatasetMatchConfig.EXHAUSTIVE
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = noise_px
    with pycolmap.Database.open(path) as database:
        reconstruction = pycolmap.synthesize_dataset(options, database)
        pycolmap.synthesize_noise(noise, reconstruction, database)
        pair_ids, geometries = database.read_two_view_geometries()
        true_inliers = {
            pair_id: np.array(geometry.inlier_matches, dtype=np.uint32)
            for pair_id, geometry in zip(pair_ids, geometries, strict=True)
        }
        database.clear_two_view_geometries()
    return SyntheticScene(path, reconstruction, true_inliers)


# Rendered image sets (synthesize_image_set): images and their camera, 640 x 480 SIMPLE_RADIAL
# without distortion.
NUM_IMAGES = 6
CAMERA_PARAMS = (1500.0, 320.0, 240.0, 0.0)


def write_gt_json(reconstruction: pycolmap.Reconstruction, path: Path, tilt: dict | None = None):
    """gt.json of a reconstruction; ``tilt`` maps image names to an extra rotation (degrees,
    about the camera's x axis, centre kept)."""
    entries = {}
    for image in reconstruction.images.values():
        pose = image.cam_from_world()
        delta = rotation_from_axis_angle(np.radians([(tilt or {}).get(image.name, 0.0), 0, 0]))
        camera = reconstruction.cameras[image.camera_id]
        entries[image.name] = {
            # Any model's K (its distortion, zero in these scenes, is left out).
            "K": camera.calibration_matrix().tolist(),
            "R": (delta @ pose.rotation.matrix()).tolist(),
            "t": (delta @ pose.translation).tolist(),
            "width": camera.width,
            "height": camera.height,
        }
    path.write_text(json.dumps(entries))
    return path


def synthesize_image_set(folder: Path) -> pycolmap.Reconstruction:
    """Render NUM_IMAGES images of a synthetic scene (pycolmap's synthesizer) into ``folder``.

    Few, spread out points with small patches keep the rendered features apart, so SIFT
    finds and matches them (dense patches overlap and give almost no matches).
    """
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = NUM_IMAGES
    options.num_points3D = 150
    options.num_points2D_without_point3D = 0
    options.camera_width, options.camera_height = 640, 480
    options.camera_params = list(CAMERA_PARAMS)
    folder.mkdir(parents=True)
    # The scene database is only the synthesizer's output: the tests extract their own.
    with pycolmap.Database.open(folder.parent / "scene.db") as database:
        truth = pycolmap.synthesize_dataset(options, database)
    image_options = pycolmap.SyntheticImageOptions()
    image_options.feature_patch_radius = 8
    pycolmap.synthesize_images(image_options, truth, folder)
    return truth


@pytest.fixture
def make_scene(tmp_path: Path) -> Callable[..., SyntheticScene]:
    """Factory: ``make_scene(name="database.db", **make_synthetic_database_kwargs)``."""

    def make(name: str = "database.db", **kwargs: object) -> SyntheticScene:
        return make_synthetic_database(tmp_path / name, **kwargs)

    return make


@pytest.fixture
def synthetic_scene(make_scene: Callable[..., SyntheticScene]) -> SyntheticScene:
    """Six images (two cameras with prior focal lengths), 300 points, 70 % inlier matches."""
    return make_scene()


def pytest_configure(config: pytest.Config) -> None:
    # One intra-op thread: the kill test runs a second torch process, and two processes that
    # each spin two OpenMP threads on two cores run 30x slower than one thread each.
    import torch

    torch.set_num_threads(1)


def labelled_pairs(scene: SyntheticScene) -> list[tuple[np.ndarray, np.ndarray]]:
    """(corr [M, 4], distances [M]) per pair, normalized exactly as verify normalizes.

    The synthesizer's truth is exact, so true inliers get distance 0 and outliers 1.
    """
    from scnet_sfm.colmap import ColmapDatabase
    from scnet_sfm.inputs import PairReader

    pairs = []
    with ColmapDatabase(scene.database_path) as db:
        reader = PairReader(db)
        for pair in db.iter_pairs():
            truth = {tuple(row) for row in scene.true_inliers[pair.pair_id]}
            inlier = np.array([tuple(row) in truth for row in pair.matches])
            pairs.append((reader.read(pair).corr, np.where(inlier, 0.0, 1.0).astype(np.float32)))
    return pairs


@pytest.fixture(scope="session")
def tiny_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny SC-Net trained for ~30 s on synthetic scenes of other seeds than the tests'.

    Enough to separate inliers from outliers on synthesize_dataset scenes (wide baselines
    around an object), so verification tests measure the pipeline, not a random network.
    """
    import torch

    from scnet_sfm.model import SCNet, SCNetConfig
    from scnet_sfm.model.loss import LossConfig, scnet_loss
    from scnet_sfm.model.weights import save_weights

    folder = tmp_path_factory.mktemp("tiny-model")
    data = []
    for seed, ratio in ((100, 0.3), (101, 0.6)):
        scene = make_synthetic_database(
            folder / f"train-{seed}.db", inlier_match_ratio=ratio, images_per_camera=4, seed=seed
        )
        data += labelled_pairs(scene)
    torch.manual_seed(0)
    model = SCNet(SCNetConfig.preset("tiny")).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    loss_config = LossConfig(regression_start_step=10**9)  # labels only: no true E needed
    for step in range(150):
        chosen = [data[i] for i in rng.choice(len(data), 8)]
        n = min(len(corr) for corr, _ in chosen)
        corr = torch.from_numpy(np.stack([c[:n] for c, _ in chosen]))
        distances = torch.from_numpy(np.stack([d[:n] for _, d in chosen]))
        essential = torch.eye(3).expand(len(chosen), 3, 3)
        loss, _ = scnet_loss(model(corr), distances, essential, None, step, loss_config)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return save_weights(model.eval(), folder / "tiny.safetensors")


def rrd_chunks(path: Path) -> list:
    """The chunks of a rerun recording, read with rerun's own API."""
    from rerun.chunk import RrdReader

    return list(RrdReader(path).stream())


def rrd_entities(path: Path) -> dict[str, set[str]]:
    """Entity path -> component columns (``Archetype:field``) of a recording."""
    found: dict[str, set[str]] = {}
    for chunk in rrd_chunks(path):
        names = chunk.to_record_batch().schema.names
        found.setdefault(chunk.entity_path, set()).update(n for n in names if ":" in n)
    return found


def rrd_rows(path: Path, entity: str, column: str) -> list:
    """Every logged value of one component column of one entity, in file order."""
    values = []
    for chunk in rrd_chunks(path):
        batch = chunk.to_record_batch()
        if chunk.entity_path == entity and column in batch.schema.names:
            values.extend(batch.column(column).to_pylist())
    return values


def wait_for_journal_lines(path: Path, process, lines: int, timeout_s: float = 120) -> None:
    """Wait until the verify ``process`` has journaled ``lines`` batches of ``path`` (or has
    ended, or the timeout passed): the moment a test interrupts or races it."""
    from scnet_sfm.colmap import journal_path

    journal = journal_path(path)
    deadline = time.time() + timeout_s
    while time.time() < deadline and process.poll() is None:
        if journal.exists() and journal.read_text().count("\n") >= lines:
            return
        time.sleep(0.01)


def start_verify(path: Path, weights: Path, *extra: str, launcher: tuple[str, ...] = ()):
    """``scnet-sfm verify PATH --weights WEIGHTS --quiet EXTRA`` in a subprocess with one
    OpenMP thread (``launcher``: e.g. torchrun's module and flags before ``-m scnet_sfm.cli``)."""
    command = [sys.executable, *launcher, "-m", "scnet_sfm.cli", "verify", str(path)]
    command += ["--weights", str(weights), "--quiet", *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def free_port() -> int:
    """A free local TCP port for a process group's rendezvous."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def join_as_rank(rank: int, world_size: int, port: int) -> None:
    """Set the torchrun environment of ``rank`` in this (mp.spawn-started) process."""
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        WORLD_SIZE=str(world_size),
        LOCAL_WORLD_SIZE=str(world_size),
    )


def facade_pair(seed: int = 0):
    """A pair of views of a facade (plane z = 10) with 30 % of the scene off the plane, and
    uniform outliers: keypoints, matches (i, i) and which of them are planar / true."""
    rng = np.random.default_rng(seed)
    camera = pycolmap.Camera(
        model="SIMPLE_PINHOLE", width=1000, height=800, params=[800.0, 500.0, 400.0]
    )
    planar = np.c_[rng.uniform(-4, 4, (420, 2)), np.full(420, 10.0)]
    off_plane = np.c_[rng.uniform(-3, 3, (180, 2)), rng.uniform(4, 8, 180)]
    points = np.vstack([planar, off_plane])
    rotation = pycolmap.Rotation3d(np.array([0.0, 0.15, 0.0]))
    cam2_from_world = pycolmap.Rigid3d(rotation, np.array([-2.0, 0.1, 0.3]))
    first = np.array([camera.img_from_cam(p) for p in points])
    second = np.array([camera.img_from_cam(cam2_from_world * p) for p in points])
    outliers = rng.uniform(0, 1, (300, 4)) * [1000, 800, 1000, 800]
    keypoints1 = np.vstack([first, outliers[:, :2]]) + rng.normal(scale=0.3, size=(900, 2))
    keypoints2 = np.vstack([second, outliers[:, 2:]]) + rng.normal(scale=0.3, size=(900, 2))
    kinds = np.array(["plane"] * 420 + ["off"] * 180 + ["outlier"] * 300)
    return camera, keypoints1, keypoints2, kinds


def counting_matches(seen: list):
    """pycolmap's two-view estimator, recording how many matches each call was given (patch
    ``pycolmap.estimate_two_view_geometry`` with it)."""
    estimate = pycolmap.estimate_two_view_geometry

    def recording(camera1, points1, camera2, points2, matches, options):
        seen.append(len(matches))
        return estimate(camera1, points1, camera2, points2, matches, options)

    return recording


class FixedCamera:
    """A PairReader stand-in whose every image has one camera."""

    def __init__(self, camera):
        self._camera = camera

    def camera(self, image_id: int) -> pycolmap.Camera:
        return self._camera


def pair_input(keypoints1, keypoints2):
    """A PairInput of matches (i, i) between two keypoint arrays of equal length."""
    from scnet_sfm.colmap import ImagePair
    from scnet_sfm.inputs import PairInput

    count = len(keypoints1)
    matches = np.repeat(np.arange(count, dtype=np.uint32)[:, None], 2, axis=1)
    pair = ImagePair(pycolmap.image_pair_to_pair_id(1, 2), 1, 2, matches)
    return PairInput(
        pair, np.zeros((count, 4), np.float32), np.ones(count, bool), keypoints1, keypoints2
    )


def written_inliers(path: Path) -> dict[int, set[tuple[int, int]]]:
    """The inlier matches of every pair with a stored geometry, as sets of (i, j)."""
    from scnet_sfm.colmap import ColmapDatabase

    with ColmapDatabase(path) as db:
        result = {}
        for pair_id in db.pair_ids():
            geometry = db.geometry(*pycolmap.pair_id_to_image_pair(pair_id))
            if geometry is not None:
                result[pair_id] = {tuple(r) for r in np.asarray(geometry.inlier_matches)}
        return result

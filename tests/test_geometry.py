"""geometry: normalization, epipolar errors, estimation through pycolmap, mapping end to end."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from conftest import counting_matches

from scnet_sfm.colmap import ColmapDatabase
from scnet_sfm.epipolar import symmetric_epipolar_distance
from scnet_sfm.two_view import (
    GeometryError,
    GeometryOptions,
    estimate_geometry,
    estimate_geometry_from_sample,
    geometry_from_inliers,
    has_known_focal,
    is_verified,
    normalize_keypoints,
    sampson_error,
)

CONFIG = pycolmap.TwoViewGeometryConfiguration
RNG_SEED = 7


def make_camera(model: str, params: list[float], prior: bool = True) -> pycolmap.Camera:
    camera = pycolmap.Camera.create_from_model_id(
        1, getattr(pycolmap.CameraModelId, model), 1.0, 640, 480
    )
    camera.params = params
    camera.has_prior_focal_length = prior
    return camera


def random_rays(count: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) rays at z = 1 inside a moderate field of view."""
    return np.column_stack([rng.uniform(-0.4, 0.4, (count, 2)), np.ones(count)])


def relative_pose(rng: np.random.Generator) -> pycolmap.Rigid3d:
    quaternion = np.append(rng.normal(0, 0.1, 3), 1.0)
    rotation = pycolmap.Rotation3d(quaternion / np.linalg.norm(quaternion))
    return pycolmap.Rigid3d(rotation, rng.normal(0, 1, 3))


def two_view_points(rng: np.random.Generator, count: int = 50):
    """Exact normalized correspondences of random 3D points and their pose."""
    pose = relative_pose(rng)
    points3D = random_rays(count, rng) * rng.uniform(4, 8, (count, 1))
    in_cam2 = points3D @ pose.rotation.matrix().T + pose.translation
    return pose, points3D[:, :2] / points3D[:, 2:], in_cam2[:, :2] / in_cam2[:, 2:]


def true_pose(reconstruction: pycolmap.Reconstruction, pair_id: int) -> pycolmap.Rigid3d:
    image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
    cam2_from_world = reconstruction.images[image_id2].cam_from_world()
    return cam2_from_world * reconstruction.images[image_id1].cam_from_world().inverse()


def pair_inputs(db: ColmapDatabase, pair_id: int):
    image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
    return (
        db.camera_of(image_id1),
        db.keypoints(image_id1),
        db.camera_of(image_id2),
        db.keypoints(image_id2),
    )


# --------------------------------------------------------------------------- normalization


@pytest.mark.parametrize(
    ("model", "params"),
    [
        ("OPENCV", [500.0, 510.0, 320.0, 240.0, -0.2, 0.05, 0.001, -0.002]),
        ("RADIAL", [500.0, 320.0, 240.0, -0.15, 0.03]),
    ],
)
def test_normalize_keypoints_inverts_the_projection(model, params):
    camera = make_camera(model, params)
    rays = random_rays(200, np.random.default_rng(RNG_SEED))
    pixels = camera.img_from_cam(rays)
    normalized = normalize_keypoints(camera, pixels)
    assert normalized.shape == (200, 2) and normalized.dtype == np.float64
    np.testing.assert_allclose(normalized, rays[:, :2], atol=1e-8)


def test_normalize_keypoints_keeps_failed_rows_as_nan():
    camera = make_camera("RADIAL", [500.0, 320.0, 240.0, -0.15, 0.03])
    normalized = normalize_keypoints(camera, np.array([[320.0, 240.0], [np.nan, 10.0]]))
    np.testing.assert_allclose(normalized[0], [0.0, 0.0], atol=1e-12)
    assert np.isnan(normalized[1]).all()
    assert normalize_keypoints(camera, np.zeros((0, 2))).shape == (0, 2)
    with pytest.raises(GeometryError, match=r"shape \(N, 2\)"):
        normalize_keypoints(camera, np.zeros((3, 3)))


def test_has_known_focal():
    assert has_known_focal(make_camera("SIMPLE_PINHOLE", [500.0, 320.0, 240.0], prior=True))
    assert not has_known_focal(make_camera("SIMPLE_PINHOLE", [500.0, 320.0, 240.0], prior=False))


# --------------------------------------------------------------------------- epipolar errors


def test_epipolar_errors_vanish_on_exact_correspondences():
    pose, x1, x2 = two_view_points(np.random.default_rng(RNG_SEED))
    essential = pycolmap.essential_matrix_from_pose(pose)
    assert sampson_error(essential, x1, x2).max() < 1e-20
    assert symmetric_epipolar_distance(essential, x1, x2).max() < 1e-20


def test_epipolar_errors_agree_with_their_definitions():
    rng = np.random.default_rng(RNG_SEED)
    pose, x1, x2 = two_view_points(rng)
    x2 = x2 + rng.normal(0, 0.01, x2.shape)
    essential = pycolmap.essential_matrix_from_pose(pose)

    expected_sampson = pycolmap.compute_squared_sampson_error(x1, x2, essential)
    np.testing.assert_allclose(sampson_error(essential, x1, x2), expected_sampson, rtol=1e-9)

    def squared_distance_to_lines(points, lines):
        residual = np.sum(np.column_stack([points, np.ones(len(points))]) * lines, axis=1)
        return residual**2 / (lines[:, 0] ** 2 + lines[:, 1] ** 2)

    homogeneous1 = np.column_stack([x1, np.ones(len(x1))])
    homogeneous2 = np.column_stack([x2, np.ones(len(x2))])
    expected_symmetric = squared_distance_to_lines(
        x2, homogeneous1 @ essential.T
    ) + squared_distance_to_lines(x1, homogeneous2 @ essential)
    np.testing.assert_allclose(
        symmetric_epipolar_distance(essential, x1, x2), expected_symmetric, rtol=1e-6
    )


def test_epipolar_errors_check_shapes():
    with pytest.raises(GeometryError, match=r"\(3, 3\) matrix"):
        sampson_error(np.eye(2), np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(GeometryError, match="as many rows"):
        symmetric_epipolar_distance(np.eye(3), np.zeros((2, 2)), np.zeros((1, 2)))


# --------------------------------------------------------------------------- estimation


def test_estimate_geometry_on_true_inliers_recovers_the_pose(synthetic_scene):
    with ColmapDatabase(synthetic_scene.database_path) as db:
        for pair_id, inliers in list(synthetic_scene.true_inliers.items())[:5]:
            geometry = estimate_geometry(*pair_inputs(db, pair_id), inliers)
            truth = true_pose(synthetic_scene.reconstruction, pair_id)
            assert geometry.config == CONFIG.CALIBRATED
            assert geometry.E is not None and geometry.cam2_from_cam1 is not None
            assert len(geometry.inlier_matches) >= 0.95 * len(inliers)
            rotation_error = geometry.cam2_from_cam1.rotation.angle_to(truth.rotation)
            assert np.degrees(rotation_error) < 1.0
            direction = truth.translation / np.linalg.norm(truth.translation)
            assert np.dot(geometry.cam2_from_cam1.translation, direction) > np.cos(np.radians(5))


def test_without_prior_focal_lengths_the_geometry_is_uncalibrated(make_scene):
    scene = make_scene(prior_focal_length=False)
    with ColmapDatabase(scene.database_path) as db:
        pair_id = min(scene.true_inliers)
        geometry = estimate_geometry(*pair_inputs(db, pair_id), scene.true_inliers[pair_id])
    assert geometry.config == CONFIG.UNCALIBRATED
    assert geometry.F is not None and geometry.cam2_from_cam1 is not None


@pytest.mark.parametrize(
    ("translation", "depth_range", "expected"),
    [
        ([1.0, 0.1, 0.05], (6.0, 6.0), CONFIG.PLANAR),
        ([0.0, 0.0, 0.0], (4.0, 8.0), CONFIG.PANORAMIC),
    ],
)
def test_planar_and_panoramic_pairs_also_get_a_pose(translation, depth_range, expected):
    rng = np.random.default_rng(RNG_SEED)
    camera = make_camera("SIMPLE_PINHOLE", [800.0, 320.0, 240.0])
    rotation = relative_pose(rng).rotation
    points3D = random_rays(300, rng) * rng.uniform(*depth_range, (300, 1))
    pixels1 = camera.img_from_cam(points3D)
    pixels2 = camera.img_from_cam(points3D @ rotation.matrix().T + translation)
    matches = np.stack([np.arange(300), np.arange(300)], axis=1)
    geometry = estimate_geometry(camera, pixels1, camera, pixels2, matches)
    assert geometry.config == expected
    assert geometry.H is not None and geometry.cam2_from_cam1 is not None
    assert np.degrees(geometry.cam2_from_cam1.rotation.angle_to(rotation)) < 0.1


def test_estimation_is_deterministic_with_a_seed(synthetic_scene):
    pair_id = min(synthetic_scene.true_inliers)
    with ColmapDatabase(synthetic_scene.database_path) as db:
        matches = next(db.iter_pairs([pair_id])).matches
        first = estimate_geometry(*pair_inputs(db, pair_id), matches)
        second = estimate_geometry(*pair_inputs(db, pair_id), matches)
    np.testing.assert_array_equal(first.inlier_matches, second.inlier_matches)


def test_geometry_from_inliers_writes_the_network_inliers(synthetic_scene):
    pair_id = min(synthetic_scene.true_inliers)
    true_rows = {tuple(row) for row in synthetic_scene.true_inliers[pair_id]}
    with ColmapDatabase(synthetic_scene.database_path) as db:
        matches = next(db.iter_pairs([pair_id])).matches
        is_true = np.array([tuple(row) in true_rows for row in matches])
        # The "network" accepts every true inlier plus 20 outliers.
        is_inlier = is_true.copy()
        is_inlier[np.flatnonzero(~is_true)[:20]] = True
        geometry = geometry_from_inliers(*pair_inputs(db, pair_id), matches[is_inlier])
        kept = {tuple(row) for row in geometry.inlier_matches}
        assert kept == {tuple(row) for row in matches[is_inlier]}  # the paper's decision
        assert is_verified(geometry)
        assert geometry.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        truth = synthetic_scene.reconstruction
        image1, image2 = pycolmap.pair_id_to_image_pair(pair_id)
        true_pose = (
            truth.image(image2).cam_from_world() * truth.image(image1).cam_from_world().inverse()
        )
        angle = (geometry.cam2_from_cam1.rotation * true_pose.rotation.inverse()).angle()
        assert np.rad2deg(angle) < 1.0  # the 20 outliers do not throw off the pose

        weak = geometry_from_inliers(*pair_inputs(db, pair_id), matches[is_true][:10])
        assert not is_verified(weak)  # fewer than min_num_inliers


@pytest.mark.parametrize(
    ("translation", "depth_range", "expected"),
    [
        ([1.0, 0.1, 0.05], (4.0, 8.0), CONFIG.UNCALIBRATED),
        ([1.0, 0.1, 0.05], (6.0, 6.0), CONFIG.PLANAR),
    ],
)
def test_a_sampled_estimate_counts_its_inliers_over_every_match(
    monkeypatch, translation, depth_range, expected
):
    """The cascade's decisive pairs: pycolmap sees only the sample, and the geometry it finds
    is the one of all the matches, with every inlier among them written."""
    rng = np.random.default_rng(RNG_SEED)
    camera = make_camera("SIMPLE_PINHOLE", [800.0, 320.0, 240.0], prior=False)
    rotation = relative_pose(rng).rotation
    count = 3000
    points3D = random_rays(count, rng) * rng.uniform(*depth_range, (count, 1))
    pixels1 = camera.img_from_cam(points3D) + rng.normal(0, 0.5, (count, 2))
    pixels2 = camera.img_from_cam(points3D @ rotation.matrix().T + translation)
    outliers = rng.random(count) < 0.1
    pixels2[outliers] = rng.uniform(0, 480, (outliers.sum(), 2))
    matches = np.stack([np.arange(count), np.arange(count)], axis=1)
    seen = []
    monkeypatch.setattr(pycolmap, "estimate_two_view_geometry", counting_matches(seen))
    options = GeometryOptions()
    sampled = estimate_geometry_from_sample(
        camera, pixels1, camera, pixels2, matches, options, sample_size=500
    )
    full = estimate_geometry(camera, pixels1, camera, pixels2, matches, options)
    assert seen == [500, count]
    assert sampled.config == full.config == expected
    mine, theirs = ({tuple(row) for row in g.inlier_matches} for g in (sampled, full))
    assert len(mine) > 2 * 500
    assert len(mine ^ theirs) <= 0.01 * len(mine | theirs)
    angle = sampled.cam2_from_cam1.rotation.angle_to(full.cam2_from_cam1.rotation)
    assert np.degrees(angle) < 0.5
    small = estimate_geometry_from_sample(
        camera, pixels1, camera, pixels2, matches[:400], options, sample_size=500
    )
    assert seen[-1] == 400 and is_verified(small)  # fewer than the sample: all of them


def test_out_of_range_matches_are_refused_not_crashing():
    camera = make_camera("SIMPLE_PINHOLE", [500.0, 320.0, 240.0])
    points = np.random.default_rng(RNG_SEED).uniform(0, 480, (100, 2))
    matches = np.stack([np.arange(100), np.arange(100)], axis=1)
    matches[5, 1] = 100  # one past the keypoints: pycolmap would read out of bounds
    with pytest.raises(GeometryError, match="out of range"):
        estimate_geometry(camera, points, camera, points, matches)
    with pytest.raises(GeometryError, match="integer array"):
        estimate_geometry(camera, points, camera, points, matches.astype(float))


def test_options_map_to_pycolmap_and_validate():
    options = GeometryOptions(min_num_inliers=30, max_error_px=2.0, random_seed=3).to_pycolmap()
    assert options.min_num_inliers == 30 and options.compute_relative_pose
    assert options.ransac.max_error == 2.0 and options.ransac.random_seed == 3
    with pytest.raises(GeometryError, match="confidence"):
        GeometryOptions(confidence=1.0)


# --------------------------------------------------------------------------- end to end


def test_incremental_mapping_registers_every_image_from_written_geometries(
    synthetic_scene, tmp_path
):
    path = synthetic_scene.database_path
    with ColmapDatabase(path) as db:
        items = []
        for pair in db.iter_pairs():
            geometry = estimate_geometry(*pair_inputs(db, pair.pair_id), pair.matches)
            items.append(
                (pair.image_id1, pair.image_id2, geometry if is_verified(geometry) else None)
            )
        db.write_geometries(items)
        assert len(db.verified_pair_ids()) == len(items)

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = 1
    options.random_seed = 0
    options.extract_colors = False
    models = pycolmap.incremental_mapping(path, tmp_path, tmp_path / "sparse", options)
    assert len(models) == 1
    assert models[0].num_reg_images() == len(synthetic_scene.reconstruction.images)

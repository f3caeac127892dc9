"""Rendered repeated-structure scenes: the truth of every pair is known."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from scnet_sfm.data.doppelganger import SceneOptions, StreetOptions, write_scene
from scnet_sfm.epipolar import essential_from_pose, relative_pose, sampson_error
from scnet_sfm.errors import ConfigError
from scnet_sfm.evaluate import load_ground_truth


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    options = SceneOptions(num_views=16, image_size=(320, 240), angle_jitter_deg=0.0)
    return write_scene(tmp_path_factory.mktemp("doppelganger"), options)


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    options = StreetOptions(num_views=8, num_bays=4, image_size=(320, 240), seed=3)
    return write_scene(tmp_path_factory.mktemp("street"), options)


def _homography_inliers(scene, index1: int, index2: int) -> tuple[np.ndarray, np.ndarray]:
    """SIFT matches (ratio test) between two views that fit one homography (RANSAC, 3 px)."""
    sift = cv2.SIFT_create()
    features = [
        sift.detectAndCompute(cv2.imread(str(scene.image_dir / scene.names[i]), 0), None)
        for i in (index1, index2)
    ]
    knn = cv2.BFMatcher().knnMatch(features[0][1], features[1][1], k=2)
    good = [m for m, n in knn if m.distance < 0.8 * n.distance]
    x1 = np.float64([features[0][0][m.queryIdx].pt for m in good]) + 0.5  # COLMAP's pixels
    x2 = np.float64([features[1][0][m.trainIdx].pt for m in good]) + 0.5
    if len(good) < 4:
        return x1[:0], x2[:0]
    _, mask = cv2.findHomography(x1, x2, cv2.RANSAC, 3.0)
    inliers = mask.ravel().astype(bool)
    return x1[inliers], x2[inliers]


def _true_epipolar_error_px(scene, index1: int, index2: int, x1, x2) -> np.ndarray:
    view1, view2 = scene.views[index1], scene.views[index2]
    rotation, translation = relative_pose(view1.R, view1.t, view2.R, view2.t)
    essential = essential_from_pose(rotation, translation)
    fundamental = np.linalg.inv(view2.K).T @ essential @ np.linalg.inv(view1.K)
    return np.sqrt(sampson_error(fundamental, x1, x2))


def _share_off_the_true_geometry(scene, index1: int, index2: int) -> tuple[int, float]:
    x1, x2 = _homography_inliers(scene, index1, index2)
    if not len(x1):
        return 0, 0.0
    return len(x1), float(np.mean(_true_epipolar_error_px(scene, index1, index2, x1, x2) > 4.0))


def test_opposite_views_match_the_same_picture_on_different_walls(scene):
    # 16 views, 22.5 degrees apart: view i + 8 faces the wall opposite view i's, which
    # carries the same picture; a pairwise test accepts the best of those pairs...
    opposite = max(_share_off_the_true_geometry(scene, i, i + 8) for i in range(8))
    assert opposite[0] >= 30
    assert opposite[1] > 0.9  # ...and its matches are wrong
    neighbours = max(_share_off_the_true_geometry(scene, i, i + 1) for i in range(0, 16, 2))
    assert neighbours[0] >= 30
    assert neighbours[1] < 0.1


def test_neighbours_overlap_and_close_the_ring(scene):
    names = scene.names
    assert all(scene.is_true_pair(names[i], names[(i + 1) % 16]) for i in range(16))


def test_far_views_of_a_street_match_the_same_windows_in_other_bays(street):
    # 8 views along 4 bays of 4 units, 9 units from the facade, 60 degrees wide: a view
    # spans about 10 units of it, and views 0 and 2 share nothing with views 6 and 7...
    names = street.names
    far = [(i, j) for i in (0, 2) for j in (6, 7)]
    assert not any(street.is_true_pair(names[i], names[j]) for i, j in far)
    # ...yet they see the same windows, which SIFT matches consistently with one homography.
    assert max(len(_homography_inliers(street, i, j)[0]) for i, j in far) >= 30
    assert all(street.is_true_pair(names[i], names[i + 1]) for i in range(7))
    neighbours = max(_share_off_the_true_geometry(street, i, i + 1) for i in range(0, 7, 2))
    assert neighbours[0] >= 30 and neighbours[1] < 0.1


def test_scene_folder_holds_images_and_ground_truth(scene):
    assert sorted(p.name for p in scene.image_dir.iterdir()) == sorted(scene.names)
    truth = load_ground_truth(scene.folder / "gt.json")
    assert set(truth.views) == set(scene.names)


@pytest.mark.parametrize("layout", [SceneOptions, StreetOptions])
def test_same_seed_same_scene(tmp_path, layout):
    options = layout(num_views=4, image_size=(160, 120), seed=5)
    first, again = (
        write_scene(tmp_path / "first", options),
        write_scene(tmp_path / "again", options),
    )
    assert again.true_pairs == first.true_pairs
    image = (first.image_dir / first.names[0]).read_bytes()
    assert (again.image_dir / again.names[0]).read_bytes() == image


def test_cameras_in_the_building_on_the_facade_or_under_the_ground_are_refused():
    with pytest.raises(ConfigError, match="ring_radius"):
        SceneOptions(ring_radius=4.0)
    with pytest.raises(ConfigError, match="camera_height"):
        SceneOptions(camera_height=0.0)
    with pytest.raises(ConfigError, match="street_distance"):
        StreetOptions(street_distance=1.0)
    with pytest.raises(ConfigError, match="at least 2 views"):
        StreetOptions(num_bays=1)

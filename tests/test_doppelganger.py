"""Rendered repeated-structure scenes: the truth of every pair is known."""

from __future__ import annotations

import pytest

from scnet_sfm.data.doppelganger import SceneOptions, write_scene
from scnet_sfm.errors import ConfigError
from scnet_sfm.evaluate import load_ground_truth


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    options = SceneOptions(num_views=8, image_size=(240, 180), angle_jitter_deg=0.0)
    return write_scene(tmp_path_factory.mktemp("doppelganger"), options)


def test_opposite_views_are_doppelgangers_and_neighbours_overlap(scene):
    names = scene.names  # 8 views, 45 degrees apart: view 4 faces the back of view 0's wall
    assert not scene.is_true_pair(names[0], names[4])  # same picture, no shared surface
    assert scene.is_true_pair(names[0], names[1])
    assert scene.is_true_pair(names[3], names[2])
    assert all(scene.is_true_pair(names[i], names[(i + 1) % 8]) for i in range(8))


def test_scene_folder_holds_images_and_ground_truth(scene):
    assert sorted(p.name for p in scene.image_dir.iterdir()) == sorted(scene.names)
    truth = load_ground_truth(scene.folder / "gt.json")
    assert set(truth.views) == set(scene.names)


def test_same_seed_same_scene(scene, tmp_path):
    again = write_scene(
        tmp_path, SceneOptions(num_views=8, image_size=(240, 180), angle_jitter_deg=0.0)
    )
    assert again.true_pairs == scene.true_pairs
    first = (scene.image_dir / scene.names[0]).read_bytes()
    assert (again.image_dir / scene.names[0]).read_bytes() == first


def test_cameras_inside_the_building_are_refused():
    with pytest.raises(ConfigError, match="ring_radius"):
        SceneOptions(ring_radius=4.0)

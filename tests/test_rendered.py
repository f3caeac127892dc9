"""Rendered training pairs: z-buffered views, real pycolmap SIFT matching, geometric labels."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from scnet_sfm.cli import main
from scnet_sfm.data.dataset import PairDataset
from scnet_sfm.data.rendered import (
    WRONG_MATCH_DISTANCE,
    Patch,
    RenderOptions,
    SiftPipeline,
    View,
    label_matches,
    load_textures,
    render_records,
    render_scene,
    render_view,
    transfer_errors,
    write_rendered,
)
from scnet_sfm.epipolar import rotation_from_axis_angle, symmetric_epipolar_distance
from scnet_sfm.errors import ConfigError

SMALL = RenderOptions(image_size=(320, 240), max_num_features=1024)


def _frontal(z: float, size: float, texture: np.ndarray) -> Patch:
    return Patch(
        np.array([-size / 2, -size / 2, z]), np.array([size, 0, 0]), np.array([0, size, 0]), texture
    )


def _camera(focal=300.0, rotation=None, center=None) -> View:
    K = np.array([[focal, 0, 160], [0, focal, 120], [0, 0, 1.0]])
    rotation = np.eye(3) if rotation is None else rotation
    center = np.zeros(3) if center is None else center
    return View(K, rotation, -rotation @ center)


@pytest.fixture(scope="module")
def textures():
    return load_textures(SMALL)


def test_z_buffer_keeps_the_nearest_surface_and_hides_what_it_covers():
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 255, (64, 64), dtype=np.uint8)
    patches = [_frontal(20.0, 100.0, texture), _frontal(10.0, 4.0, texture)]  # backdrop, panel
    first = _camera()
    rendering = render_view(patches, first, SMALL)
    assert rendering.surface[120, 160] == 1  # the panel in front
    assert rendering.inverse_depth[120, 160] == pytest.approx(1 / 10, rel=1e-5)
    assert rendering.surface[5, 5] == 0
    assert rendering.inverse_depth[5, 5] == pytest.approx(1 / 20, rel=1e-5)
    # Seen from 4 units to the right: a backdrop point away from the panel is visible.
    second = _camera(center=np.array([4.0, 0, 0]))
    second_rendering = render_view(patches, second, SMALL)
    on_backdrop = np.array([[300.5, 20.5]])
    backdrop_point = np.array([(300.5 - 160) / 300 * 20, (20.5 - 120) / 300 * 20, 20])
    truth = second.K @ (second.R @ backdrop_point + second.t)
    errors = transfer_errors(
        on_backdrop, first, rendering, second, second_rendering, (truth[:2] / truth[2])[None]
    )
    assert errors[0] < 1e-3  # float32 depth maps
    panel_centre = np.array([[160.0, 120.0]])  # the principal point: world (0, 0, 10)
    projected = second.K @ (second.R @ np.array([0.0, 0.0, 10.0]) + second.t)
    errors = transfer_errors(
        panel_centre,
        first,
        rendering,
        second,
        second_rendering,
        (projected[:2] / projected[2])[None],
    )
    assert errors[0] < 1e-3  # float32 depth maps
    # A backdrop point the panel hides in the second view cannot be matched correctly.
    hidden = np.array([70.5, 120.5])  # backdrop x = -6: behind the panel from x = 4
    errors = transfer_errors(
        hidden[None], first, rendering, second, second_rendering, np.zeros((1, 2))
    )
    assert rendering.surface[120, int(hidden[0])] == 0
    assert np.isinf(errors[0])


def test_labels_use_the_exact_correspondence_not_only_the_epipolar_line():
    rng = np.random.default_rng(1)
    texture = rng.integers(0, 255, (64, 64), dtype=np.uint8)
    patches = [_frontal(20.0, 100.0, texture)]
    first = _camera()
    second = _camera(
        rotation=rotation_from_axis_angle(np.array([0, -0.1, 0])), center=np.array([2.0, 0, 0])
    )
    renderings = (render_view(patches, first, SMALL), render_view(patches, second, SMALL))
    x1 = np.array([[150.5, 80.5], [200.5, 150.5], [170.5, 200.5]])
    rays = np.c_[x1, np.ones(3)] @ np.linalg.inv(first.K).T
    world = rays * 20  # on the backdrop at depth 20
    pixels = (world @ second.R.T + second.t) @ second.K.T
    x2 = pixels[:, :2] / pixels[:, 2:]
    distances, essential, rotation, translation = label_matches(
        x1, x2, first, second, renderings, SMALL
    )
    assert np.all(distances < 1e-8)
    assert np.linalg.norm(translation) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation, second.R, atol=1e-12)
    # Slide the second points 30 px along their epipolar lines: still on the line (a
    # near-epipolar look-alike), but the exact correspondence says wrong.
    lines = (
        np.c_[x1, np.ones(3)] @ (np.linalg.inv(second.K).T @ essential @ np.linalg.inv(first.K)).T
    )
    direction = np.stack([-lines[:, 1], lines[:, 0]], axis=1)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    slid = x2 + 30 * direction
    distances, *_ = label_matches(x1, slid, first, second, renderings, SMALL)
    assert np.all(distances == WRONG_MATCH_DISTANCE)


def test_rendered_scene_views_are_photos_with_sift_features(textures):
    views, photos, renderings = render_scene(np.random.default_rng([3, 0]), textures, SMALL)
    assert len(views) == len(photos) == SMALL.views_per_scene
    assert photos[0].shape == (240, 320) and photos[0].dtype == np.uint8
    assert (renderings[0].surface >= 0).mean() > 0.9  # the backdrop covers the first view
    features = SiftPipeline(SMALL).extract(photos[0])
    assert len(features.xy) > 100


def test_same_seed_gives_the_same_pairs_for_any_chunking_and_workers(tmp_path):
    one, count = write_rendered(tmp_path / "one.h5", range(0, 3), SMALL, seed=5, chunk_scenes=1)
    two, count_two = write_rendered(
        tmp_path / "two.h5", range(0, 3), SMALL, seed=5, workers=2, chunk_scenes=3
    )
    assert count == count_two > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.h5", "two.h5"]  # chunks joined
    first, second = PairDataset(one), PairDataset(two)
    assert first.names == second.names
    for index in range(len(first)):
        np.testing.assert_array_equal(first[index].corr, second[index].corr)
        np.testing.assert_array_equal(first[index].distances, second[index].distances)
    labels = np.concatenate([first[i].distances.numpy() < 1e-4 for i in range(len(first))])
    assert 0 < labels.mean() < 1  # real SIFT: inliers and outliers
    # Kept as it is when asked again; refused when the settings differ.
    assert write_rendered(one, range(0, 3), SMALL, seed=5) == (one, count)
    with pytest.raises(ConfigError, match="other settings"):
        write_rendered(one, range(0, 3), SMALL, seed=6)


def test_unknown_focal_pairs_carry_the_matrix_of_their_own_coordinates(tmp_path):
    options = dataclasses.replace(SMALL, unknown_focal_fraction=1.0, mutual_nn_fraction=0.0)
    path, _ = write_rendered(tmp_path / "pairs.h5", range(0, 2), options, seed=2)
    dataset = PairDataset(path)
    checked = 0
    for index in range(len(dataset)):
        sample = dataset[index]
        inliers = sample.distances.numpy() < 1e-4
        if inliers.sum() < 10:
            continue
        corr = sample.corr.numpy().astype(np.float64)[inliers]
        residual = symmetric_epipolar_distance(sample.E.double().numpy(), corr[:, :2], corr[:, 2:])
        assert np.median(residual) < 1e-4
        assert dataset.attrs(index)["known_focal"] == np.False_
        checked += 1
    assert checked > 0


def test_doppelganger_scenes_give_pairs_whose_consistent_matches_are_labelled_wrong():
    options = dataclasses.replace(SMALL, doppelganger_fraction=1.0)  # 8 views on a ring
    records = list(render_records(range(1), options))
    assert len(records) > 8 and all(r.corr.shape[1] == 4 for r in records)
    opposite = [r for r in records if _view_separation(r.name) == 4]  # same photo, back wall
    strongest = max(opposite, key=lambda r: len(r.distances))
    assert len(strongest.distances) >= 40
    assert np.mean(strongest.distances >= WRONG_MATCH_DISTANCE) > 0.9


def _view_separation(name: str, views: int = 8) -> int:
    first, second = map(int, name.split("_")[2:4])
    return min(second - first, views - (second - first))


def test_render_options_are_checked():
    with pytest.raises(ConfigError, match="views_per_scene"):
        RenderOptions(views_per_scene=1)
    with pytest.raises(ConfigError, match="doppelganger_views"):
        RenderOptions(doppelganger_views=3)
    with pytest.raises(ConfigError, match="doppelganger_fraction"):
        RenderOptions(doppelganger_fraction=1.5)
    with pytest.raises(ConfigError, match="texture folder"):
        load_textures(RenderOptions(texture_dirs=("/no/such/folder",)))


def test_cli_renders_and_rejects_unknown_keys_in_one_line(tmp_path):
    output = tmp_path / "pairs.h5"
    args = ["dataset", "render", str(output), "--scenes", "1", "--set", "image_size=[320,240]"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    with h5py.File(output) as handle:
        assert "rendered" in handle.attrs["generator"]
    result = CliRunner().invoke(main, [*args[:5], "--set", "no_such_key=1"])
    assert result.exit_code == 1
    assert "unknown RenderOptions key(s) no_such_key" in result.output
    assert "Traceback" not in result.output

"""Training pairs from COLMAP reconstructions and from OANet dumps."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from scnet_sfm.cli import main
from scnet_sfm.colmap import ColmapDatabase
from scnet_sfm.data.dataset import PairDataset
from scnet_sfm.data.from_colmap import (
    SKIP_FEW_MATCHES,
    SKIP_UNREGISTERED,
    ExportOptions,
    export_colmap_pairs,
)
from scnet_sfm.data.oanet_hdf5 import convert_oanet, read_oanet
from scnet_sfm.epipolar import essential_from_pose, rotation_from_axis_angle
from scnet_sfm.errors import DataError
from scnet_sfm.inputs import PairReader
from scnet_sfm.train import TrainConfig, fit

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "train"


@pytest.fixture
def exported(synthetic_scene, tmp_path):
    """The synthetic scene's true model written to a folder, and its export."""
    model_dir = tmp_path / "sparse" / "0"
    model_dir.mkdir(parents=True)
    synthetic_scene.reconstruction.write(model_dir)
    output = tmp_path / "pairs.h5"
    report = export_colmap_pairs(synthetic_scene.database_path, model_dir, output)
    return synthetic_scene, model_dir, output, report


def test_labels_match_the_true_inliers_and_corr_is_what_verify_reads(exported):
    scene, _, output, report = exported
    dataset = PairDataset(output)
    assert report.pairs_written == report.pairs_total == len(dataset) == 15
    assert report.skipped == {}
    labels, truth = [], []
    with ColmapDatabase(scene.database_path) as db:
        reader = PairReader(db)
        pairs = {pair.pair_id: pair for pair in db.iter_pairs()}
        for index in range(len(dataset)):
            sample = dataset[index]
            pair = pairs[int(dataset.attrs(index)["pair_id"])]
            np.testing.assert_array_equal(sample.corr.numpy(), reader.read(pair).corr)
            true_rows = {tuple(row) for row in scene.true_inliers[pair.pair_id]}
            truth.append([tuple(row) in true_rows for row in pair.matches])
            labels.append(sample.distances.numpy() < 1e-4)
            assert np.linalg.norm(sample.t.numpy()) == pytest.approx(1.0)
    labels, truth = np.concatenate(labels), np.concatenate(truth)
    assert (labels & truth).sum() / labels.sum() > 0.95  # precision
    assert (labels & truth).sum() / truth.sum() > 0.95  # recall


def test_pairs_of_unregistered_images_are_skipped_and_counted(synthetic_scene, tmp_path):
    reconstruction = synthetic_scene.reconstruction
    dropped = reconstruction.images[1]
    reconstruction.deregister_frame(dropped.frame_id)
    reconstruction.write(tmp_path)
    output = tmp_path / "pairs.h5"
    options = ExportOptions(min_matches=10**6)
    report = export_colmap_pairs(synthetic_scene.database_path, tmp_path, output, options)
    assert report.pairs_written == 0
    assert report.skipped == {SKIP_UNREGISTERED: 5, SKIP_FEW_MATCHES: 10}
    options = ExportOptions(max_pairs=3, overwrite=True)
    report = export_colmap_pairs(synthetic_scene.database_path, tmp_path, output, options)
    dataset = PairDataset(output)
    assert report.pairs_written == len(dataset) == 3
    assert all(dropped.name not in dataset.attrs(i).values() for i in range(3))


def test_cli_exports_and_names_a_missing_model_in_one_line(exported, tmp_path):
    scene, model_dir, _, _ = exported
    runner = CliRunner()
    output = tmp_path / "cli.h5"
    args = ["dataset", "from-colmap", str(scene.database_path), str(model_dir), str(output)]
    result = runner.invoke(main, [*args, "--max-pairs", "4"])
    assert result.exit_code == 0, result.output
    assert "4 of 15 pairs written" in result.output
    assert len(PairDataset(output)) == 4
    args[3:] = [str(tmp_path / "sparse" / "9"), str(tmp_path / "other.h5")]
    result = runner.invoke(main, args)
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        f"Error: sparse model folder not found: {tmp_path / 'sparse' / '9'} (pass e.g. sparse/0)"
    ]


def test_training_runs_on_an_exported_file(exported, tmp_path):
    _, _, output, _ = exported
    values = TrainConfig.from_yaml(CONFIGS / "tiny_test.yaml").to_dict()
    values.update(steps=2, val_interval=2)
    values["data"].update(train=str(output), val=str(output))
    result = fit(TrainConfig.from_dict(values), tmp_path / "run")
    assert result.weights_path.is_file()
    assert result.metrics["step"] == 2


def write_oanet_dump(path: Path, rng: np.random.Generator) -> list[dict]:
    """Two pairs in the OANet layout: ys with one column, then with two."""
    pairs = []
    with h5py.File(path, "w") as handle:
        groups = {name: handle.create_group(name) for name in ("xs", "ys", "Rs", "ts", "ratios")}
        for index, columns in enumerate((1, 2)):
            n = 20 + index
            rotation = rotation_from_axis_angle(rng.normal(size=3) * 0.2)
            translation = rng.normal(size=3)
            translation /= np.linalg.norm(translation)
            pair = {
                "xs": rng.normal(size=(1, n, 4)).astype(np.float32),
                "ys": rng.uniform(0, 2e-4, size=(n, columns)).astype(np.float32),
                "Rs": rotation,
                "ts": translation.reshape(3, 1),
                "ratios": rng.uniform(size=(n, 1)),
            }
            for name, value in pair.items():
                groups[name].create_dataset(str(index), data=value)
            pairs.append(pair)
    return pairs


def test_oanet_dump_round_trips_through_our_layout(tmp_path):
    src = tmp_path / "yfcc-sift-2000-val.hdf5"
    pairs = write_oanet_dump(src, np.random.default_rng(0))
    assert convert_oanet(src, tmp_path / "val.h5") == 2
    dataset = PairDataset(tmp_path / "val.h5")
    for index, pair in enumerate(pairs):
        sample = dataset[index]
        np.testing.assert_array_equal(sample.corr.numpy(), pair["xs"][0])
        np.testing.assert_array_equal(sample.distances.numpy(), pair["ys"][:, -1])
        np.testing.assert_allclose(sample.R.numpy(), pair["Rs"], atol=1e-6)
        np.testing.assert_allclose(sample.t.numpy(), pair["ts"][:, 0], atol=1e-6)
        expected = essential_from_pose(pair["Rs"], pair["ts"][:, 0])
        np.testing.assert_allclose(sample.E.numpy(), expected, atol=1e-6)
        assert dataset.attrs(index)["source"] == "yfcc-sift-2000-val"
    assert [r.name for r in read_oanet(src)] == ["pair_0000000", "pair_0000001"]


def test_oanet_reader_names_what_is_missing(tmp_path):
    src = tmp_path / "broken.hdf5"
    with h5py.File(src, "w") as handle:
        handle.create_group("xs")
    with pytest.raises(DataError, match="no group 'ys'"):
        list(read_oanet(src))
    with pytest.raises(DataError, match="not found"):
        list(read_oanet(tmp_path / "absent.hdf5"))

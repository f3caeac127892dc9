"""Training: config, pairs files, collate, checkpoints and resume, DDP on two CPU processes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from conftest import free_port, join_as_rank
from safetensors.torch import load_file

from scnet_sfm.data.dataset import (
    PAD_DISTANCE,
    PairDataset,
    PairRecord,
    PairSample,
    collate_pairs,
    synthetic_file,
    write_pairs,
    write_synthetic,
)
from scnet_sfm.data.synthetic import SyntheticDatasetOptions
from scnet_sfm.epipolar import essential_from_pose, rotation_from_axis_angle
from scnet_sfm.errors import ConfigError, DataError, WeightsError
from scnet_sfm.model.scnet import SCNet
from scnet_sfm.model.weights import read_metadata, save_weights
from scnet_sfm.train import (
    TrainConfig,
    fit,
    format_scores,
    plot_training_curves,
    train,
    validate_weights,
)
from scnet_sfm.train.checkpoints import RunPaths, checkpoint_paths, metrics_row, weights_label
from scnet_sfm.train.validation import pose_errors, summarize

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "train"


def tiny_config(**overrides) -> TrainConfig:
    values = TrainConfig.from_yaml(CONFIGS / "tiny_test.yaml").to_dict()
    values.update(overrides)
    return TrainConfig.from_dict(values)


# --------------------------------------------------------------------------------------------
# Config and schedule
# --------------------------------------------------------------------------------------------


def test_config_rejects_unknown_keys():
    with pytest.raises(ConfigError, match="stepz"):
        TrainConfig.from_dict({"stepz": 10})
    with pytest.raises(ConfigError, match="fov"):
        TrainConfig.from_dict({"data": {"synthetic": {"pairs": {"fov": [0.3, 1.0]}}}})
    with pytest.raises(ConfigError, match="preset"):
        TrainConfig.from_dict({"model": "huge"})


def test_shipped_configs_parse():
    for path in sorted(CONFIGS.glob("*.yaml")):
        TrainConfig.from_yaml(path)


def test_schedule_scales_with_run_length():
    config = TrainConfig(steps=1000)  # ConvMatch: halved once 80k of 500k steps are done
    assert config.lr_at(0) == config.lr_at(159) == pytest.approx(1e-4)
    assert config.lr_at(160) == config.lr_at(999) == pytest.approx(5e-5)
    linear = TrainConfig(steps=1000, lr_schedule="linear")
    assert linear.lr_at(0) == pytest.approx(1e-4)
    assert linear.lr_at(80) == pytest.approx(1e-4 - 9.6e-5 / 2)
    assert linear.lr_at(160) == pytest.approx(4e-6)
    assert linear.lr_at(999) == pytest.approx(4e-6)
    with pytest.raises(ConfigError, match="lr_schedule"):
        TrainConfig(lr_schedule="cosine")
    assert config.loss_config().regression_start_step == 40
    assert TrainConfig(regression_start_fraction=None).loss_config() == config.loss


def test_validation_summary_follows_oanet():
    # Pairs: P 1 R 0.5, P 0.5 R 1, and one without predicted or true inliers (P = R = 0).
    counts = np.array([[2, 2, 4], [2, 4, 2], [0, 0, 0]])
    scores = summarize(counts, [1.0, 6.0, 12.0], loss=0.5)
    assert (scores["precision"], scores["recall"]) == pytest.approx((0.5, 0.5))
    assert scores["f_score_of_means"] == pytest.approx(
        0.5
    )  # F of the means, not the mean per-pair F (4/9)
    assert scores["map5"] == pytest.approx(1 / 3)
    assert scores["map20"] == pytest.approx((1 / 3 + 2 / 3 + 1 + 1) / 4)
    assert scores["median_pose_error_deg"] == 6.0


def test_pose_errors_of_recovered_poses():
    rng = np.random.default_rng(0)
    rotation = rotation_from_axis_angle(np.radians([2.0, -5.0, 1.0]))
    translation = np.array([1.0, 0.2, 0.1]) / np.linalg.norm([1.0, 0.2, 0.1])
    points = np.column_stack([rng.uniform(-1, 1, (50, 2)), rng.uniform(4, 8, 50)])
    x1 = points[:, :2] / points[:, 2:]
    moved = points @ rotation.T + translation
    corr = np.hstack([x1, moved[:, :2] / moved[:, 2:]])
    essential = essential_from_pose(rotation, translation)
    inliers = np.ones(50, bool)
    errors = pose_errors(essential, corr, inliers, rotation, translation)
    assert errors == pytest.approx((0.0, 0.0), abs=1e-4)
    tilted = rotation_from_axis_angle(np.radians([0.0, 3.0, 0.0])) @ rotation
    assert pose_errors(essential, corr, inliers, tilted, translation)[0] == pytest.approx(3.0)
    four = np.arange(50) < 4  # below the five-point minimum: a failure
    assert pose_errors(essential, corr, four, rotation, translation) == (180.0, 90.0)


# --------------------------------------------------------------------------------------------
# Pairs files and collate
# --------------------------------------------------------------------------------------------


def record(n: int, seed: int, **kwargs) -> PairRecord:
    rng = np.random.default_rng(seed)
    return PairRecord(
        corr=rng.normal(size=(n, 4)).astype(np.float32),
        distances=rng.uniform(size=n).astype(np.float32),
        E=rng.normal(size=(3, 3)),
        R=np.eye(3),
        t=np.array([1.0, 0.0, 0.0]),
        **kwargs,
    )


def test_pairs_file_round_trips(tmp_path):
    records = [record(5, 0, source="test", image1="a.jpg", image2="b.jpg"), record(9, 1)]
    assert write_pairs(tmp_path / "p.h5", records, attrs={"note": "x"}) == 2
    dataset = PairDataset(tmp_path / "p.h5")
    assert len(dataset) == 2
    assert dataset.sizes == [5, 9]
    for index, expected in enumerate(records):
        sample = dataset[index]
        np.testing.assert_array_equal(sample.corr.numpy(), expected.corr)
        np.testing.assert_array_equal(sample.distances.numpy(), expected.distances)
        np.testing.assert_allclose(sample.E.numpy(), expected.E, rtol=1e-6)
    assert dataset.attrs(0) == {"source": "test", "image1": "a.jpg", "image2": "b.jpg"}
    with pytest.raises(DataError, match="exists"):
        write_pairs(tmp_path / "p.h5", records)
    with pytest.raises(DataError, match="distances"):
        bad = record(4, 2)
        write_pairs(
            tmp_path / "q.h5", [PairRecord(bad.corr, bad.distances[:2], bad.E, bad.R, bad.t)]
        )


def test_write_synthetic_is_deterministic(tmp_path):
    options = SyntheticDatasetOptions(num_correspondences=(50, 80))
    a = PairDataset(write_synthetic(tmp_path / "a.h5", 3, options, seed=7))
    b = PairDataset(write_synthetic(tmp_path / "b.h5", 3, options, seed=7))
    c = PairDataset(write_synthetic(tmp_path / "c.h5", 3, options, seed=8))
    assert all(50 <= n <= 80 for n in a.sizes)
    for i in range(3):
        assert torch.equal(a[i].corr, b[i].corr)
        labels = a[i].distances < 1e-4
        assert 0 < labels.sum() < len(labels)
    assert not torch.equal(a[0].corr, c[0].corr)


def sample(index: int, n: int) -> PairSample:
    return PairSample(
        index, torch.rand(n, 4), torch.rand(n), torch.eye(3), torch.eye(3), torch.ones(3)
    )


def test_synthetic_file_is_kept_with_its_settings_and_refused_with_others(tmp_path):
    options = SyntheticDatasetOptions(num_correspondences=(50, 80))
    path = synthetic_file(tmp_path / "s.h5", 2, options, seed=3)
    made = path.stat().st_mtime_ns
    assert synthetic_file(path, 2, options, seed=3) == path
    assert path.stat().st_mtime_ns == made  # kept, not written again
    with pytest.raises(DataError, match="other settings"):
        synthetic_file(path, 2, options, seed=4)


def test_collate_pads_with_a_mask():
    samples = [sample(0, 3), sample(1, 5)]
    batch = collate_pairs(samples)
    assert batch.corr.shape == (2, 5, 4)
    assert batch.mask.tolist() == [[True] * 3 + [False] * 2, [True] * 5]
    assert torch.equal(batch.corr[0, :3], samples[0].corr)
    assert torch.all(batch.corr[0, 3:] == 0)
    assert torch.all(batch.distances[0, 3:] == PAD_DISTANCE)
    assert batch.index.tolist() == [0, 1]


def test_collate_subsamples_large_pairs_reproducibly():
    samples = [sample(0, 3), sample(1, 50)]
    first = collate_pairs(samples, max_correspondences=10, seed=1, epoch=2)
    again = collate_pairs(samples[::-1], max_correspondences=10, seed=1, epoch=2)
    other_epoch = collate_pairs(samples, max_correspondences=10, seed=1, epoch=3)
    assert first.corr.shape == (2, 10, 4)
    assert first.mask.sum(-1).tolist() == [3, 10]
    assert torch.equal(first.corr[1], again.corr[0])  # independent of batch order
    assert not torch.equal(first.corr[1], other_epoch.corr[1])
    rows = {tuple(r) for r in samples[1].corr.tolist()}
    assert all(tuple(r) in rows for r in first.corr[1].tolist())


# --------------------------------------------------------------------------------------------
# Training runs
# --------------------------------------------------------------------------------------------


def test_training_writes_checkpoints_metrics_config_and_resumes(tmp_path):
    config = tiny_config()
    straight = tmp_path / "straight"
    weights = train(config, straight)
    assert weights == straight / "weights.safetensors"
    assert TrainConfig.from_yaml(straight / "config.yaml") == config
    rows = [json.loads(line) for line in (straight / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4]
    assert {
        "f_score_of_means",
        "precision",
        "recall",
        "map5",
        "map20",
        "val_loss",
        "train_loss",
    } <= set(rows[0])
    assert sorted(p.name for p in (straight / "checkpoints").iterdir()) == [
        "step_0000002.pt",
        "step_0000002.safetensors",
        "step_0000004.pt",
        "step_0000004.safetensors",
    ]
    metadata = read_metadata(weights)
    assert metadata["steps"] == "4"
    assert "val_f_score_of_means" in metadata
    assert "wall_time_s" in metadata

    # A run interrupted after validating step 4 but before its checkpoint was complete.
    resumed = tmp_path / "resumed"
    shutil.copytree(straight, resumed)
    for name in ("step_0000004.pt", "step_0000004.safetensors"):
        (resumed / "checkpoints" / name).unlink()
    (resumed / "weights.safetensors").unlink()
    result = fit(config, resumed, resume=True)
    steps = [
        json.loads(line)["step"] for line in (resumed / "metrics.jsonl").read_text().splitlines()
    ]
    assert steps == [2, 4]
    expected = load_file(str(weights))
    for key, value in load_file(str(result.weights_path)).items():
        assert torch.equal(value, expected[key]), key  # same data, same Adam state: same run

    with pytest.raises(ConfigError, match="already holds a run"):
        train(config, straight)
    with pytest.raises(ConfigError, match="differs"):
        train(tiny_config(steps=6), straight, resume=True)


def test_init_weights_start_a_new_run_from_a_file(tmp_path):
    config = tiny_config(steps=2, lr=1e-12, lr_final=1e-12)
    initial = SCNet(config.model_config())
    torch.nn.init.normal_(next(initial.parameters()))  # unlike the seeded initialization
    path = save_weights(initial, tmp_path / "initial.safetensors")
    weights = train(
        tiny_config(steps=2, lr=1e-12, lr_final=1e-12, init_weights=str(path)), tmp_path / "run"
    )
    for key, value in load_file(str(weights)).items():
        torch.testing.assert_close(value, initial.state_dict()[key], atol=1e-6, rtol=0)

    other = SCNet(TrainConfig.from_dict({"model": "small"}).model_config())
    mismatch = save_weights(other, tmp_path / "small.safetensors")
    with pytest.raises(WeightsError, match="another architecture"):
        train(tiny_config(init_weights=str(mismatch)), tmp_path / "mismatch")


def test_validate_weights_reproduces_the_runs_final_validation_and_curves_plot(tmp_path):
    weights = train(tiny_config(), tmp_path / "run")
    final = json.loads((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()[-1])
    data = {**tiny_config().to_dict()["data"], "val": str(tmp_path / "run" / "data" / "val.h5")}
    scores = validate_weights(tiny_config(data=data), weights)
    for key in ("val_loss", "precision", "recall", "f_score_of_means", "map5", "map20"):
        assert scores[key] == pytest.approx(final[key], abs=1e-6), key
    figure = plot_training_curves(
        tmp_path / "run" / "metrics.jsonl", scores, tmp_path / "curve.png", "generated"
    )
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "F of means 0." in format_scores(scores) or "F of means 1." in format_scores(scores)


def test_a_resumed_run_from_before_the_f_score_rename_still_plots(tmp_path):
    scores = {"val_loss": 1.0, "precision": 0.5, "recall": 0.4, "map5": 0.0, "map20": 0.1}
    old = {"step": 2, "train_loss": 1.0, **scores, "f1": 0.44}  # the key of earlier versions
    new = {"step": 4, "train_loss": 1.0, **scores, "f_score_of_means": 0.44}
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text(f"{json.dumps(old)}\n{json.dumps(new)}\n")
    assert metrics_row(json.dumps(old)) == new | {"step": 2}
    figure = plot_training_curves(metrics, new, tmp_path / "curve.png", "generated")
    assert figure.stat().st_size > 0


def ddp_worker(rank: int, world_size: int, port: int, config: dict, output_dir: str) -> None:
    join_as_rank(rank, world_size, port)
    result = fit(TrainConfig.from_dict(config), output_dir)
    state = {k: v.detach().clone() for k, v in result.model.state_dict().items()}
    torch.save(state, Path(output_dir) / f"rank{rank}.pt")


def test_ddp_on_two_cpu_processes_keeps_ranks_identical(tmp_path):
    config = tiny_config(steps=2, val_interval=2).to_dict()
    mp.spawn(ddp_worker, args=(2, free_port(), config, str(tmp_path)), nprocs=2, join=True)
    rank0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    rank1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    for key, value in rank0.items():
        assert torch.equal(value, rank1[key]), key
    torch.manual_seed(0)
    initial = SCNet(TrainConfig.from_dict(config).model_config()).state_dict()
    assert any(not torch.equal(initial[k], v) for k, v in rank0.items())  # it did train
    assert read_metadata(tmp_path / "weights.safetensors")["world_size"] == "2"


def ddp_error_worker(rank: int, world_size: int, port: int, config: dict, output_dir: str):
    try:
        ddp_worker(rank, world_size, port, config, output_dir)
    except ConfigError as error:
        (Path(output_dir) / f"rank{rank}.error").write_text(str(error))


def test_ddp_error_on_rank_zero_reaches_every_rank(tmp_path):
    (tmp_path / "config.yaml").write_text("steps: 1\n")  # a run already lives here
    config = tiny_config(steps=2).to_dict()
    mp.spawn(ddp_error_worker, args=(2, free_port(), config, str(tmp_path)), nprocs=2, join=True)
    assert "already holds a run" in (tmp_path / "rank0.error").read_text()
    assert "rank 0 could not prepare" in (tmp_path / "rank1.error").read_text()


def test_fine_tuning_needs_init_weights(tmp_path):
    from scnet_sfm.train import TrainConfig

    with pytest.raises(ConfigError, match="names no init_weights to fine-tune"):
        TrainConfig.for_fine_tuning(CONFIGS / "tiny_test.yaml")
    start = tmp_path / "start.safetensors"
    config = TrainConfig.for_fine_tuning(CONFIGS / "tiny_test.yaml", [f"init_weights={start}"])
    assert config.init_weights is not None


def test_weights_label_tells_checkpoints_of_different_runs_apart(tmp_path):
    config = TrainConfig()
    runs = [RunPaths.create(tmp_path / run, config) for run in ("rs", "rs_lowlr")]
    checkpoints = [checkpoint_paths(run, 1600)[0] for run in runs]
    labels = [weights_label(path) for path in checkpoints]
    assert labels == ["rs-step_0001600", "rs_lowlr-step_0001600"]
    assert weights_label(runs[0].weights) == "weights"

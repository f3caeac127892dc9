"""The pipeline scripts as a user runs them: in a subprocess, never imported (pipelines/ is not a
package; what they do is tested on the library functions they drive, tests/test_baselines.py)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import synthesize_image_set, write_gt_json

from scnet_sfm.train import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
PIPELINES = sorted(path.name for path in (ROOT / "pipelines").glob("*.py"))
CONFIGS = ROOT / "configs" / "train"


def run_pipeline(name: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    command = [sys.executable, str(ROOT / "pipelines" / name), *args]
    return subprocess.run(command, capture_output=True, text=True, env=env, cwd=ROOT)


@pytest.mark.parametrize("name", PIPELINES)
def test_every_pipeline_imports_and_shows_its_usage(name):
    result = run_pipeline(name, "--help")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"Usage: {name}")


def test_no_pipeline_usage_names_a_machine_path():
    for name in PIPELINES:
        text = (ROOT / "pipelines" / name).read_text()
        assert "/work/" not in text and "../shared" not in text, name


def test_train_small_starts_each_stage_from_the_one_before_and_installs(tmp_path):
    stage1 = tmp_path / "tiny_first.yaml"
    stage1.write_text((CONFIGS / "tiny_test.yaml").read_text())
    # A second stage whose own init_weights is a file that does not exist: the chain must
    # replace it with stage 1's weights, or training would fail.
    stage2 = tmp_path / "tiny_second.yaml"
    stage2.write_text(stage1.read_text() + f"init_weights: {tmp_path / 'missing.safetensors'}\n")
    installed = tmp_path / "package" / "shipped.safetensors"
    args = [str(tmp_path / "out"), str(stage1), str(stage2), "--install", str(installed)]
    result = run_pipeline("train_small.py", *args)
    assert result.returncode == 0, result.stderr

    first = tmp_path / "out" / "1-tiny_first" / "weights.safetensors"
    second = tmp_path / "out" / "2-tiny_second"
    saved = TrainConfig.from_yaml(second / "config.yaml")
    assert Path(saved.init_weights) == first
    assert installed.read_bytes() == (second / "weights.safetensors").read_bytes()
    assert "val_f_score_of_means" in result.stdout
    # Resuming a finished chain trains nothing more and installs the same weights.
    again = run_pipeline("train_small.py", *args, "--resume")
    assert again.returncode == 0, again.stderr
    assert installed.read_bytes() == (second / "weights.safetensors").read_bytes()


def test_compare_weights_reports_held_apart_and_test_scenes_apart(tiny_weights, tmp_path):
    # One rendered image set as both a held-apart scene (labelled by COLMAP's own model of
    # it) and a test scene (its true cameras in gt.json).
    test_scene = tmp_path / "strecha" / "synthetic-test"
    truth = synthesize_image_set(test_scene / "images")
    write_gt_json(truth, test_scene / "gt.json")
    args = [
        *("--pseudo-one-camera", f"held={test_scene / 'images'}"),
        *("--strecha", str(tmp_path / "strecha"), "--weights", str(tiny_weights)),
        *("--work", str(tmp_path / "work"), "--seed", "0", "--seed", "1", "--device", "cpu"),
        *("--output", str(tmp_path / "table.md")),
    ]
    result = run_pipeline("compare_weights.py", *args)
    assert result.returncode == 0, result.stderr
    text = (tmp_path / "table.md").read_text()
    rows = [line.split(" | ") for line in text.splitlines() if line.startswith("| held |")]
    rows += [line.split(" | ") for line in text.splitlines() if line.startswith("| synthetic-")]
    # 2 scenes x 2 matchings x 2 methods x 2 seeds, each verified on its own copy.
    assert len(rows) == 16
    assert {(r[1], r[2], r[3]) for r in rows} == {
        (m, w, s) for m in ("mnn", "ratio") for w in ("colmap", tiny_weights.stem) for s in "01"
    }
    held, test = text.split("held-apart scenes (the rule):")[1].split("test scenes")
    for section in (held, test):
        gaps = [line for line in section.splitlines() if line.startswith("| mnn | tiny")]
        assert len(gaps) == 1 and gaps[0].count("|") == 5
    assert sorted(p.name for p in (tmp_path / "work" / "raw").iterdir()) == [
        "held",
        "synthetic-test",
    ]
    # A rerun scores the finished copies again without verifying them again; a copy whose
    # record names other weights is verified again.
    copies = sorted((tmp_path / "work" / "runs").rglob("*.db"))
    written = {copy: copy.stat().st_mtime_ns for copy in copies}
    stale = tmp_path / "work/runs/held/mnn" / f"{tiny_weights.stem}-seed1.db.done.json"
    stale.write_text(stale.read_text().replace("weights_sha256=", "weights_sha256=0"))
    again = run_pipeline("compare_weights.py", *args)
    assert again.returncode == 0, again.stderr
    assert (tmp_path / "table.md").read_text() == text
    rewritten = [copy.name for copy in copies if copy.stat().st_mtime_ns != written[copy]]
    assert rewritten == [f"{tiny_weights.stem}-seed1.db"]


def test_a_user_error_is_one_line_without_a_traceback(tmp_path):
    (tmp_path / "scene").mkdir()  # no sparse/0, raw.db or colmap.db
    weights = tmp_path / "small.safetensors"
    weights.write_bytes(b"")
    args = [str(tmp_path / "scene"), "--weights", str(weights), "--work", str(tmp_path / "work")]
    result = run_pipeline("compare_weights.py", *args)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.startswith("Error: ") and "sparse" in result.stderr
    missing = run_pipeline("train_small.py", str(tmp_path / "out"), str(tmp_path / "none.yaml"))
    assert missing.returncode == 1 and "Traceback" not in missing.stderr
    assert "none.yaml" in missing.stderr
    twice = run_pipeline(
        "bench_graph.py", "--work", str(tmp_path / "bench"), "--mapping-seeds", "1,1"
    )
    assert twice.returncode == 1 and "Traceback" not in twice.stderr
    assert twice.stderr.startswith("Error: mapping seeds must be distinct")
    (tmp_path / "photos").mkdir()
    alone = run_pipeline(
        "bench_graph.py", "--work", str(tmp_path / "bench"), "--phototourism",
        str(tmp_path / "photos"), "--collection",
    )  # fmt: skip
    assert alone.returncode == 1 and "Traceback" not in alone.stderr
    assert alone.stderr.startswith("Error: a collection needs two or more distinct scenes")


def test_logit_sweep_prints_the_model_cards_measures(synthetic_scene, tiny_weights, tmp_path):
    model = tmp_path / "sparse"
    model.mkdir()
    synthetic_scene.reconstruction.write(str(model))
    table = tmp_path / "sweep.md"
    scene = f"synthetic={synthetic_scene.database_path}:{model}"
    args = ["--scene", scene, "--weights", str(tiny_weights), "--output", str(table)]
    result = run_pipeline("logit_sweep.py", *args)
    assert result.returncode == 0, result.stderr
    row = table.read_text().splitlines()[-1].strip("|").split("|")
    name, weights, best_f, _, f_at_zero, kept, true = (cell.strip() for cell in row)
    assert (name, weights) == ("synthetic", tiny_weights.stem)
    assert 0 < float(f_at_zero) <= float(best_f) <= 1
    assert 0 < float(kept.rstrip(" %")) <= 100
    assert 60 <= float(true.rstrip(" %")) <= 80  # the scene's matches are 70 % inliers
    bad = run_pipeline("logit_sweep.py", "--scene", "no-colon", "--weights", str(tiny_weights))
    assert bad.returncode == 2 and "NAME=RAW.db:GT" in bad.stderr
    same_name = tmp_path / "copy" / tiny_weights.name
    same_name.parent.mkdir()
    shutil.copy(tiny_weights, same_name)
    twice = run_pipeline("logit_sweep.py", *args[:4], "--weights", str(same_name))
    assert twice.returncode == 1 and "distinct names" in twice.stderr


def test_logit_sweep_names_checkpoints_by_their_run(synthetic_scene, tiny_weights, tmp_path):
    model = tmp_path / "sparse"
    model.mkdir()
    synthetic_scene.reconstruction.write(str(model))
    args = ["--scene", f"synthetic={synthetic_scene.database_path}:{model}"]
    for run in ("rs", "rs_lowlr"):
        checkpoint = tmp_path / run / "checkpoints" / "step_0001600.safetensors"
        checkpoint.parent.mkdir(parents=True)
        shutil.copy(tiny_weights, checkpoint)
        args += ["--weights", str(checkpoint)]
    result = run_pipeline("logit_sweep.py", *args)
    assert result.returncode == 0, result.stderr
    names = [line.split("|")[2].strip() for line in result.stdout.splitlines()[2:]]
    assert names == ["rs-step_0001600", "rs_lowlr-step_0001600"]


def test_device_train_brings_back_weights_or_the_latest_checkpoint(tmp_path):
    tiny = ["device=cpu", "num_threads=1", "batch_size=2", "val_batch_size=2", "val_interval=1"]
    tiny += ["data.synthetic.train_pairs=4", "data.synthetic.val_pairs=2"]
    tiny += ["data.max_correspondences=200", "data.synthetic.pairs.num_correspondences=[100,200]"]
    args = [arg for key in tiny for arg in ("--set", key)]

    def device_train(name: str, seconds: int, steps: int) -> subprocess.CompletedProcess:
        env = {
            **os.environ,
            "OUT": str(tmp_path / name),
            "TRAIN_RUN": str(tmp_path / f"{name}-run"),
            "TRAIN_SECONDS": str(seconds),
        }
        command = ["bash", "pipelines/device_train.sh", *args, "--set", f"steps={steps}"]
        return subprocess.run(command, capture_output=True, text=True, env=env, cwd=ROOT)

    finished = device_train("finished", 300, 1)
    assert finished.returncode == 0, finished.stderr
    assert (tmp_path / "finished" / "weights.safetensors").is_file()
    assert (tmp_path / "finished" / "metrics.jsonl").is_file()
    # Stopped by its time budget: the latest checkpoint comes back instead.
    stopped = device_train("stopped", 20, 100_000)
    assert stopped.returncode == 0, stopped.stderr
    assert "training exit 124" in stopped.stdout
    kept = sorted(path.name for path in (tmp_path / "stopped").glob("step_*.safetensors"))
    assert len(kept) == 1 and not (tmp_path / "stopped" / "weights.safetensors").exists()

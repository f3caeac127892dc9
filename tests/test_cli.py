"""The click layer: commands call the library and turn user errors into one line."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from scnet_sfm.cli import main


def test_model_info_reports_parameters():
    result = CliRunner().invoke(main, ["model-info", "--preset", "small"])
    assert result.exit_code == 0, result.output
    assert "grid_size: 8" in result.output
    assert "parameters:" in result.output


def test_model_info_bad_weights_is_one_line(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not weights")
    result = CliRunner().invoke(main, ["model-info", "--weights", str(bad)])
    assert result.exit_code == 1
    assert "Traceback" not in result.output
    assert result.output.strip().startswith("Error:")
    assert len(result.output.strip().splitlines()) == 1


def test_train_command_runs_a_config_with_overrides(tmp_path):
    config = Path(__file__).parents[1] / "configs" / "train" / "tiny_test.yaml"
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", str(config), str(out), "--set", "steps=2"])
    assert result.exit_code == 0, result.output
    assert (out / "weights.safetensors").is_file()
    assert "weights:" in result.output
    bad = CliRunner().invoke(main, ["train", "tiny_test", str(tmp_path / "b"), "--set", "stpes=2"])
    assert bad.exit_code == 1
    assert "stpes" in bad.stderr and "Traceback" not in bad.output


def test_help_loads_neither_torch_nor_pycolmap():
    code = (
        "import sys; from click.testing import CliRunner; from scnet_sfm.cli import main; "
        "result = CliRunner().invoke(main, ['--help']); assert result.exit_code == 0; "
        "print(sorted(m for m in ('torch', 'pycolmap', 'cv2', 'scipy') if m in sys.modules))"
    )
    loaded = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert loaded.stdout.strip() == "[]"


def test_every_command_takes_config_and_set():
    for command in ("verify", "evaluate", "reconstruct", "run", "train"):
        result = CliRunner().invoke(main, [command, "--help"])
        assert result.exit_code == 0, result.output
        assert "--config" in result.output or command == "train", command
        assert "--set KEY=VALUE" in result.output, command


def test_unknown_preset_is_one_line(tmp_path):
    result = CliRunner().invoke(main, ["verify", str(tmp_path / "db.db"), "--config", "hybird"])
    assert result.exit_code == 1
    assert "no verify preset named 'hybird'; known: hybrid, threshold" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_a_bug_keeps_its_traceback(monkeypatch, tmp_path):
    """Only ScnetError becomes a one-line message: anything else is a bug and propagates."""
    from scnet_sfm import config

    def broken(*args, **kwargs):
        raise ValueError("a shape error inside the library")

    monkeypatch.setattr(config, "load_options", broken)
    result = CliRunner().invoke(main, ["verify", str(tmp_path / "db.db")])
    assert isinstance(result.exception, ValueError)


def test_the_wheel_ships_presets_and_weights(tmp_path):
    """`--config loose` must work from a non-editable install: the presets are package data."""
    pytest.importorskip("setuptools")
    root = Path(__file__).parents[1]
    # Built from a copy: an in-tree build leaves build/ behind, whose stale files a later
    # wheel would ship.
    source = tmp_path / "source"
    for name in ("scnet_sfm", "configs"):
        shutil.copytree(
            root / name, source / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__")
        )
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(root / name, source / name)
    wheels = tmp_path / "wheels"
    command = [sys.executable, "-m", "pip", "wheel", str(source), "--no-deps"]
    subprocess.run(
        [*command, "--no-build-isolation", "-q", "-w", str(wheels)],
        check=True,
        capture_output=True,
    )
    (wheel,) = wheels.glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    presets = {p.relative_to(root).as_posix() for p in (root / "configs").glob("*/*.yaml")}
    assert presets and {f"scnet_sfm/{p}" for p in presets} <= names
    assert "scnet_sfm/model/weights/scnet-small.safetensors" in names


def test_config_prints_a_preset_that_loads_back(tmp_path):
    result = CliRunner().invoke(main, ["config", "run", "loose", "--set", "matching.overlap=3"])
    assert result.exit_code == 0, result.output
    assert "presets: calibrated, default, global, loose, sequential" in result.output
    saved = tmp_path / "mine.yaml"
    saved.write_text(result.output)
    again = CliRunner().invoke(main, ["config", "run", str(saved)])
    assert again.output.splitlines()[1:] == result.output.splitlines()[1:]
    assert "  mutual_nn: true\n" in result.output and "  overlap: 3\n" in result.output


def fake_run(monkeypatch, error=None):
    """Replace pipeline.run: returns the arguments `scnet-sfm run` passed, or raises ``error``."""
    from scnet_sfm import pipeline

    calls = []

    def run(images, workspace, options, recording, **kwargs):
        calls.append((options, kwargs))
        if error is not None:
            raise error
        raise SystemExit(0)

    monkeypatch.setattr(pipeline, "run", run)
    return calls


def test_ctrl_c_says_that_a_rerun_resumes(monkeypatch, tmp_path):
    fake_run(monkeypatch, KeyboardInterrupt())
    result = CliRunner().invoke(main, ["run", str(tmp_path), str(tmp_path / "ws")])
    assert result.exit_code == 130
    assert "run the same command again to resume" in result.output
    assert "Aborted!" not in result.output


@pytest.mark.parametrize(("given", "pycolmap", "verify"), [("0", -1, 0), ("3", 3, 3)])
def test_num_threads_zero_is_all_cores_in_every_stage(
    monkeypatch, tmp_path, given, pycolmap, verify
):
    calls = fake_run(monkeypatch)
    CliRunner().invoke(main, ["run", str(tmp_path), str(tmp_path / "ws"), "--num-threads", given])
    ((options, kwargs),) = calls
    assert options.extraction.num_threads == options.reconstruct.num_threads == pycolmap
    assert options.matching.num_threads == pycolmap
    assert kwargs["verify_run"].num_threads == verify


def test_thread_and_device_flags_have_one_meaning_and_help():
    for name, command in main.commands.items():
        for param in command.params:
            if param.name == "num_threads":
                assert "(0: all cores)" in param.help, name
                assert isinstance(param.type, click.IntRange) and param.type.min == 0, name
            if param.name == "device":
                assert param.help, name

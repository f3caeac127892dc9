"""The click layer: commands call the library and turn user errors into one line."""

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
    from pathlib import Path

    config = Path(__file__).parents[1] / "configs" / "train" / "tiny_test.yaml"
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", str(config), str(out), "--set", "steps=2"])
    assert result.exit_code == 0, result.output
    assert (out / "weights.safetensors").is_file()
    assert "weights:" in result.output
    bad = CliRunner().invoke(main, ["train", "tiny_test", str(tmp_path / "b"), "--set", "stpes=2"])
    assert bad.exit_code == 1
    assert "stpes" in bad.stderr and "Traceback" not in bad.output

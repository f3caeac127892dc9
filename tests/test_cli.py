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

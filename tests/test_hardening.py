"""What a new user hit (issue 14): read-only and locked databases, NaN, backups, batch-size
independence, corrupt rows, two runs at once, and the wording of errors and summaries."""

from __future__ import annotations

import contextlib
import hashlib
import json
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
from click.testing import CliRunner

from scnet_sfm.cli import main
from scnet_sfm.errors import WeightsError
from scnet_sfm.model import SCNet, SCNetConfig
from scnet_sfm.model.weights import load_weights, save_weights
from scnet_sfm.verify import VerifyReport


def digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ------------------------------------------------------------------------------- weights


def test_mis_shaped_weights_name_the_keys(tmp_path):
    model = SCNet(SCNetConfig.preset("tiny"))
    path = save_weights(model, tmp_path / "w.safetensors")
    from safetensors.torch import load_file, save_file

    state = load_file(str(path))
    state["head.weight"] = torch.zeros(3, 3)  # unexpected
    key = "layers.0.head.weight"
    state[key] = torch.zeros(7, 7)  # mis-shaped
    save_file(state, str(path), metadata={"config": json.dumps(model.config.to_dict())})
    with pytest.raises(WeightsError) as error:
        load_weights(path)
    message = str(error.value)
    assert "\n" not in message
    assert "0 missing" not in message
    assert f"1 mis-shaped: {key} (7, 7)" in message
    assert "1 unexpected: head.weight" in message


def test_non_finite_weights_are_refused_when_loading(tmp_path):
    model = SCNet(SCNetConfig.preset("tiny"))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.fill_(float("nan"))  # what a diverged training run saves
    path = save_weights(model, tmp_path / "nan.safetensors")
    with pytest.raises(WeightsError, match="NaN or infinite") as error:
        load_weights(path)
    assert "\n" not in str(error.value)


# ------------------------------------------------------------------------------- summary


def test_summary_says_one_pair_not_one_pairs():
    report = VerifyReport("x.db", pairs_total=1, pairs_verified=1, inliers=1, matches=1)
    summary = report.summary()
    assert "1 pair verified" in summary
    assert "1 inlier of 1 match;" in summary
    assert "1 pairs" not in summary
    assert "2 matches" in VerifyReport("x.db", matches=2).summary()


# ------------------------------------------------------------------------------- corrupt rows


def corrupt_first_pair(path: Path, change) -> tuple[str, str]:
    """Replace the first pair's matches row by ``change(matches) -> (rows, blob)``; returns the
    pair's image names."""
    with contextlib.closing(sqlite3.connect(path)) as connection, connection:
        pair_id, rows, data = connection.execute(
            "SELECT pair_id, rows, data FROM matches WHERE rows > 0 ORDER BY pair_id LIMIT 1"
        ).fetchone()
        matches = np.frombuffer(data, dtype=np.uint32).reshape(rows, 2).copy()
        rows, data = change(matches)
        connection.execute(
            "UPDATE matches SET rows = ?, data = ? WHERE pair_id = ?", (rows, data, pair_id)
        )
        names = dict(connection.execute("SELECT image_id, name FROM images"))
    return tuple(names[i] for i in pycolmap.pair_id_to_image_pair(pair_id))


def index_past_keypoints(matches):
    matches[0, 1] = 10**6
    return len(matches), matches.tobytes()


def short_blob(matches):
    return len(matches), matches.tobytes()[:-8]


@pytest.mark.parametrize(
    ("change", "problem"),
    [(index_past_keypoints, "matches keypoint 1000000 of"), (short_blob, "matches blob of")],
)
def test_corrupt_matches_are_one_line_naming_the_pair(
    synthetic_scene, tiny_weights, change, problem
):
    path = synthetic_scene.database_path
    names = corrupt_first_pair(path, change)
    before, listing = digest(path), sorted(p.name for p in path.parent.iterdir())
    result = CliRunner().invoke(main, ["verify", str(path), "--weights", str(tiny_weights)])
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert problem in result.stderr
    assert f"pair ({names[0]!r}, {names[1]!r})" in result.stderr
    assert digest(path) == before
    assert sorted(p.name for p in path.parent.iterdir()) == listing  # no backup, no journal

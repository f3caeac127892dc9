"""What a new user hit (issue 14): read-only and locked databases, NaN, backups, batch-size
independence, corrupt rows, two runs at once, and the wording of errors and summaries."""

from __future__ import annotations

import json

import pytest
import torch

from scnet_sfm.errors import WeightsError
from scnet_sfm.model import SCNet, SCNetConfig
from scnet_sfm.model.weights import load_weights, save_weights
from scnet_sfm.verify import VerifyReport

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

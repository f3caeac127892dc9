"""SC-Net model, loss and weights: shapes, invariances, gradients, learning, persistence."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from scnet_sfm.data.synthetic import (
    SyntheticDatasetOptions,
    SyntheticPairOptions,
    random_batch,
    random_pair,
    sample_pair_options,
)
from scnet_sfm.errors import ConfigError, WeightsError
from scnet_sfm.model import SCNet, SCNetConfig, weighted_eight_point
from scnet_sfm.model.loss import (
    LossConfig,
    adaptive_temperature,
    classification_loss,
    scnet_loss,
)
from scnet_sfm.model.scnet import PositionAwareAttention, masked_instance_norm
from scnet_sfm.model.weights import load_weights, save_weights

TINY = SCNetConfig.preset("tiny")


def make_model(config=TINY, seed=0):
    torch.manual_seed(seed)
    return SCNet(config).eval()


def random_corr(batch, n, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(batch, n, 4, generator=generator) * 2 - 1


@pytest.mark.parametrize("n", [8, 50, 2000, 5000])
def test_output_shapes(n):
    config = SCNetConfig.preset("small")
    model = make_model(config)
    with torch.no_grad():
        out = model(random_corr(2, n))
    assert out["logits"].shape == (2, n)
    assert out["weights"].shape == (2, n)
    assert out["E"].shape == (2, 3, 3)
    assert len(out["logits_per_layer"]) == config.num_layers
    assert len(out["E_per_layer"]) == config.num_layers
    assert torch.isfinite(out["logits"]).all() and torch.isfinite(out["E"]).all()


def test_paper_preset_runs():
    config = SCNetConfig.preset("paper")
    assert (config.num_layers, config.grid_size, config.channels) == (6, 16, 128)
    assert (config.num_heads, config.num_patches) == (4, 16)
    with torch.no_grad():
        out = make_model(config)(random_corr(1, 300))
    assert out["logits"].shape == (1, 300)
    assert len(out["logits_per_layer"]) == 6


def test_padding_with_mask_leaves_real_outputs_unchanged():
    model = make_model()
    short, long = random_corr(1, 120, seed=1), random_corr(1, 200, seed=2)
    with torch.no_grad():
        alone = model(short)
        padded = torch.cat([short, torch.full((1, 80, 4), float("nan"))], dim=1)
        batch = torch.cat([padded, long])
        mask = torch.ones(2, 200, dtype=torch.bool)
        mask[0, 120:] = False
        together = model(batch, mask=mask)
    torch.testing.assert_close(
        together["logits"][0, :120], alone["logits"][0], atol=1e-4, rtol=1e-4
    )
    torch.testing.assert_close(
        together["weights"][0, :120], alone["weights"][0], atol=1e-6, rtol=1e-4
    )
    assert torch.all(together["weights"][0, 120:] == 0)
    torch.testing.assert_close(
        together["E"][0] * torch.sign(together["E"][0, 0, 0]),
        alone["E"][0] * torch.sign(alone["E"][0, 0, 0]),
        atol=1e-4,
        rtol=1e-3,
    )


def test_context_norm_is_the_textbook_formula():
    x = random_corr(2, 300, seed=5).repeat(1, 1, 8) * 3 + 1
    expected = (x - x.mean(dim=1, keepdim=True)) / torch.sqrt(
        x.var(dim=1, keepdim=True, unbiased=False) + 1e-5
    )
    torch.testing.assert_close(masked_instance_norm(x, None), expected, atol=1e-5, rtol=1e-5)
    mask = torch.ones(2, 300, dtype=torch.bool)
    mask[1, 200:] = False
    masked = masked_instance_norm(x, mask)
    torch.testing.assert_close(masked[1, :200], masked_instance_norm(x[1:, :200], None)[0])


def test_position_aware_attention_is_equation_5():
    """The fused arithmetic (scales on q and the head scalars, one batched GEMM) computes
    softmax(Q K^T / sqrt(C_qk) + leaky_relu(alpha_h S / sqrt(C) + beta_h)) V."""
    torch.manual_seed(0)
    attention = PositionAwareAttention(32, 4).eval()
    with torch.no_grad():
        attention.alpha.uniform_(0.5, 2.0)
        attention.beta.uniform_(-1.0, 1.0)
    queries, keys = torch.randn(2, 16, 32), torch.randn(2, 50, 32)
    correlation = torch.randn(2, 16, 50) * 4
    q, k, v = (
        attention.split_heads(layer(x))
        for layer, x in ((attention.query, queries), (attention.key, keys), (attention.value, keys))
    )
    position = torch.nn.functional.leaky_relu(
        attention.alpha[None, :, None, None] * correlation[:, None] / np.sqrt(32)
        + attention.beta[None, :, None, None],
        negative_slope=0.2,
    )
    weights = torch.softmax(q @ k.transpose(-1, -2) / np.sqrt(8) + position, dim=-1)
    message = attention.merge((weights @ v).transpose(1, 2).reshape(queries.shape))
    expected = queries + attention.update(torch.cat([attention.norm(queries), message], dim=-1))
    with torch.no_grad():
        torch.testing.assert_close(
            attention(queries, keys, correlation), expected, atol=1e-5, rtol=1e-5
        )


def test_permuting_input_permutes_logits():
    model = make_model()
    corr = random_corr(1, 300, seed=3)
    permutation = torch.randperm(300, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        logits = model(corr)["logits"]
        permuted = model(corr[:, permutation])["logits"]
    torch.testing.assert_close(permuted, logits[:, permutation], atol=1e-4, rtol=1e-4)


def test_every_parameter_gets_a_gradient():
    model = make_model().train()
    corr, distances, essential = map(
        torch.from_numpy,
        random_batch(np.random.default_rng(0), 2, SyntheticPairOptions(num_correspondences=200)),
    )
    out = model(corr)
    loss, _ = scnet_loss(out, distances, essential, None, step=10**9, config=LossConfig())
    loss.backward()
    missing = [
        n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0
    ]
    assert not missing, missing


def test_loss_falls_when_overfitting_one_batch():
    model = make_model(seed=1).train()
    corr, distances, essential = map(
        torch.from_numpy,
        random_batch(np.random.default_rng(1), 4, SyntheticPairOptions(num_correspondences=256)),
    )
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    config = LossConfig(regression_start_step=0)
    losses = []
    for step in range(40):
        loss, _ = scnet_loss(model(corr), distances, essential, None, step, config)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:3])


def test_weighted_eight_point_recovers_known_essential():
    pair = random_pair(
        np.random.default_rng(5),
        SyntheticPairOptions(num_correspondences=400, inlier_ratio=(0.5, 0.5), noise=0.0),
    )
    corr = torch.from_numpy(pair.corr)[None]
    inliers = torch.from_numpy(pair.distances < 1e-10)[None].float()
    estimate = weighted_eight_point(corr, inliers)[0].double().numpy()
    truth = pair.E / np.linalg.norm(pair.E)
    error = min(np.linalg.norm(estimate - truth), np.linalg.norm(estimate + truth))
    assert error < 1e-3


def test_weighted_eight_point_solves_in_fp64():
    # Guessed-focal coordinates are small, so the unnormalized Gram matrix spans many orders of
    # magnitude: an fp32 solve was 1e-4 off there, the fp64 one is at fp32 input precision.
    options = SyntheticPairOptions(
        num_correspondences=400, inlier_ratio=(0.5, 0.5), noise=0.0, guessed_focal=True
    )
    for seed in range(3):
        pair = random_pair(np.random.default_rng(5 + seed), options)
        inliers = torch.from_numpy(pair.distances < 1e-10)[None].float()
        estimate = weighted_eight_point(torch.from_numpy(pair.corr)[None], inliers)[0]
        assert estimate.dtype == torch.float32
        truth = pair.E / np.linalg.norm(pair.E)
        estimate = estimate.double().numpy()
        assert min(np.linalg.norm(estimate - truth), np.linalg.norm(estimate + truth)) < 1e-6


def test_adaptive_temperature_is_clnets():
    threshold = 1e-4
    distances = torch.tensor([0.0, 0.5e-4, 1e-4, 0.0, 5e-4])
    labels = torch.tensor([True, True, True, False, False])
    tau = adaptive_temperature(distances, labels, threshold)
    # exp(-|d - t| / t): 1/e for a clean inlier, 1 at the threshold; outliers keep 1.
    expected = torch.tensor([np.exp(-1.0), np.exp(-0.5), 1.0, 1.0, 1.0], dtype=torch.float32)
    torch.testing.assert_close(tau, expected)


def test_inlier_weight_is_clamped_at_one():
    # 3 inliers, 1 outlier: negatives / positives = 1/3 would down-weight the inliers.
    distances = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
    logits = torch.tensor([[0.3, -0.2, 0.1, 0.4]])
    loss = classification_loss(logits, distances, None, 1e-4)
    tau = torch.tensor([[np.exp(-1.0)] * 3 + [1.0]], dtype=torch.float32)
    labels = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    expected = torch.nn.functional.binary_cross_entropy_with_logits(tau * logits, labels)
    torch.testing.assert_close(loss, expected)


@pytest.mark.parametrize("detach", [False, True])
def test_detached_soft_filter_stops_the_gradient_into_earlier_heads(detach):
    model = SCNet(replace(TINY, detach_soft_filter=detach)).train()
    out = model(random_corr(2, 64))
    out["logits"].sum().backward()  # the last layer's logits only
    # The first layer's head reaches the last logits only through soft filtering.
    gradient = model.layers[0].head.weight.grad
    assert (gradient is None or not gradient.abs().sum() > 0) == detach


def test_guessed_focal_pairs_are_what_verify_sees_without_exif():
    options = SyntheticPairOptions(
        num_correspondences=400, inlier_ratio=(0.5, 0.5), noise=0.0, field_of_view=0.8
    )
    calibrated = random_pair(np.random.default_rng(6), options)
    guessed = random_pair(np.random.default_rng(6), replace(options, guessed_focal=True))
    # The same scene and labels; coordinates scaled by f / (1.2 * image size) = 1 / (2.4 * fov).
    np.testing.assert_array_equal(guessed.distances, calibrated.distances)
    np.testing.assert_allclose(guessed.corr, calibrated.corr / (2.4 * 0.8), rtol=1e-6)
    # E is the epipolar matrix of the guessed coordinates (the calibrated one no longer fits).
    inliers = guessed.distances < 1e-10
    x1 = np.c_[guessed.corr[inliers, :2], np.ones(inliers.sum())]
    x2 = np.c_[guessed.corr[inliers, 2:], np.ones(inliers.sum())]
    assert np.abs(np.sum(x2 * (x1 @ guessed.E.T), axis=1)).max() < 1e-6
    assert np.abs(np.sum(x2 * (x1 @ calibrated.E.T), axis=1)).max() > 1e-3


def test_unknown_focal_fraction_draws_guessed_pairs():
    def draws(fraction: float) -> list[SyntheticPairOptions]:
        rng = np.random.default_rng(0)
        ranges = SyntheticDatasetOptions(unknown_focal_fraction=fraction)
        return [sample_pair_options(rng, ranges) for _ in range(200)]

    assert not any(o.guessed_focal for o in draws(0.0))
    assert 0.3 < np.mean([o.guessed_focal for o in draws(0.5)]) < 0.7
    with pytest.raises(ConfigError, match="unknown_focal_fraction"):
        SyntheticDatasetOptions(unknown_focal_fraction=1.5)


def test_weighted_eight_point_runs_in_fp32_under_autocast():
    corr = random_corr(3, 64)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        essential = weighted_eight_point(corr.bfloat16(), torch.ones(3, 64))
    assert essential.dtype == torch.float32


def test_save_and_reload_gives_identical_outputs(tmp_path):
    model = make_model(seed=2)
    path = save_weights(model, tmp_path / "m.safetensors")
    reloaded = load_weights(path)
    corr = random_corr(2, 333)
    with torch.no_grad():
        a, b = model(corr), reloaded(corr)
    assert torch.equal(a["logits"], b["logits"])
    assert torch.equal(a["E"], b["E"])
    assert reloaded.config == model.config


def test_weights_errors(tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        load_weights(tmp_path / "missing.safetensors")
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(WeightsError, match="not a readable"):
        load_weights(corrupt)
    path = save_weights(make_model(), tmp_path / "m.safetensors")
    from safetensors.torch import load_file, save_file

    state = load_file(str(path))
    state.pop(next(iter(state)))
    save_file(state, str(tmp_path / "other.safetensors"), metadata={"config": "{}"})
    with pytest.raises(WeightsError, match="does not match"):
        load_weights(tmp_path / "other.safetensors")


def test_config_rejects_unknown_keys_and_bad_values():
    with pytest.raises(ConfigError, match="unknown SCNetConfig key"):
        SCNetConfig.from_dict({"layers": 3})
    with pytest.raises(ConfigError, match="num_patches"):
        SCNetConfig(num_patches=15)
    with pytest.raises(ConfigError, match="unknown model preset"):
        SCNetConfig.preset("huge")
    assert SCNetConfig.from_dict({"encoder_depths": [1, 1]}).encoder_depths == (1, 1)


@pytest.mark.parametrize("name", ["paper", "small", "tiny"])
def test_yaml_presets_match_code_presets(name):
    from pathlib import Path

    from scnet_sfm.config import load_yaml

    path = Path(__file__).parents[1] / "configs" / "model" / f"{name}.yaml"
    assert SCNetConfig.from_dict(load_yaml(path)) == SCNetConfig.preset(name)


def test_install_weights_refuses_a_file_that_does_not_load(tmp_path):
    from scnet_sfm.model.weights import install_weights

    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not weights")
    with pytest.raises(WeightsError):
        install_weights(bad, tmp_path / "package" / "w.safetensors")
    assert not (tmp_path / "package").exists()
    good = save_weights(SCNet(SCNetConfig.preset("tiny")), tmp_path / "good.safetensors")
    installed = install_weights(good, tmp_path / "package" / "w.safetensors")
    assert load_weights(installed).config == SCNetConfig.preset("tiny")

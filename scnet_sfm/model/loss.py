"""SC-Net training loss: adaptive-temperature BCE on every layer + lambda * essential regression.

``L = sum_l BCE(tau * z_l, y) + lambda(step) * L_reg(E_l, E_gt)`` (paper, Loss Function).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class LossConfig:
    """Loss options.

    Attributes:
        inlier_threshold: label threshold on the squared symmetric epipolar distance in
            normalized coordinates (paper and OANet: 1e-4).
        regression_weight: lambda once the regression term is switched on (paper: 0.5).
        regression_start_step: step at which lambda goes from 0 to ``regression_weight``
            (paper: 20k of 500k; training configs scale it to the run length).
        geodesic_margin: clamp of the per-point epipolar error in the regression loss (OANet 0.1).
        virtual_grid: side of the grid of virtual correspondences for the regression loss.
    """

    inlier_threshold: float = 1e-4
    regression_weight: float = 0.5
    regression_start_step: int = 20_000
    geodesic_margin: float = 0.1
    virtual_grid: int = 20

    def regression_lambda(self, step: int) -> float:
        return self.regression_weight if step >= self.regression_start_step else 0.0


def adaptive_temperature(distances: torch.Tensor, labels: torch.Tensor, threshold: float):
    """CLNet's adaptive temperature, which SC-Net adopts: ``tau = exp(-|d - t| / t)`` for
    labelled inliers (1/e at d = 0, 1 at the threshold t), ``tau = 1`` for outliers.

    As in CLNet's and MSGSA's code: an inlier right at the threshold keeps the full logit, and
    a clean one at d = 0 a scaled one, so the loss on a confident inlier saturates later.
    """
    tau = torch.exp(-(distances - threshold).abs() / threshold)
    return torch.where(labels, tau, torch.ones_like(distances))


def classification_loss(logits, distances, mask, threshold: float) -> torch.Tensor:
    """Class-balanced BCE on ``tau * logits``, padding ignored: inliers weighted by
    max(negatives / positives, 1) (OANet, CLNet), so that a pair with more inliers than
    outliers does not down-weight its inliers.

    logits, distances [B, N]; mask [B, N] bool or None. Returns a scalar.
    """
    labels = distances < threshold
    valid = torch.ones_like(labels) if mask is None else mask
    positives = (labels & valid).sum(dim=-1, keepdim=True).clamp(min=1)
    negatives = (~labels & valid).sum(dim=-1, keepdim=True).clamp(min=1)
    tau = adaptive_temperature(distances, labels, threshold)
    balance = (negatives / positives).clamp(min=1)
    weight = torch.where(labels, balance, torch.ones_like(distances)) * valid
    loss = F.binary_cross_entropy_with_logits(
        tau * logits.float(), labels.float(), weight=weight.float(), reduction="none"
    )
    return (loss.sum(dim=-1) / valid.sum(dim=-1).clamp(min=1)).mean()


def virtual_correspondences(
    essential: torch.Tensor, grid: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact correspondences of a true essential matrix (OANet's virtual points).

    x1 on a grid x grid lattice over [-1, 1]^2; x2 the lattice point of the second image moved
    orthogonally onto the epipolar line E x1. Returns homogeneous [B, G*G, 3] each.
    """
    lin = torch.linspace(-1, 1, grid, device=essential.device, dtype=essential.dtype)
    v, u = torch.meshgrid(lin, lin, indexing="ij")
    points = torch.stack([u.flatten(), v.flatten(), torch.ones_like(u.flatten())], dim=-1)
    x1 = points.expand(essential.shape[0], -1, -1)
    lines = x1 @ essential.transpose(1, 2)  # l = E x1, [B, G*G, 3]
    offset = (lines * x1).sum(dim=-1, keepdim=True) / (lines[..., :2] ** 2).sum(
        dim=-1, keepdim=True
    ).clamp(min=1e-12)
    x2 = x1.clone()
    x2[..., :2] = x1[..., :2] - offset * lines[..., :2]
    return x1, x2


def symmetric_epipolar_distance(x1, x2, essential) -> torch.Tensor:
    """Squared symmetric epipolar distance (OANet's ``batch_episym``). x1, x2 [B, M, 3]."""
    lines2 = x1 @ essential.transpose(1, 2)  # E x1
    lines1 = x2 @ essential  # E^T x2
    residual = (x2 * lines2).sum(dim=-1) ** 2
    return residual * (
        1 / (lines2[..., :2] ** 2).sum(dim=-1).clamp(min=1e-15)
        + 1 / (lines1[..., :2] ** 2).sum(dim=-1).clamp(min=1e-15)
    )


def regression_loss(predicted, true, config: LossConfig) -> torch.Tensor:
    """Geometry loss of OANet / DFE: clamped epipolar error of virtual correspondences."""
    x1, x2 = virtual_correspondences(true.float(), config.virtual_grid)
    error = symmetric_epipolar_distance(x1, x2, predicted.float())
    return error.clamp(max=config.geodesic_margin).mean()


def scnet_loss(outputs: dict, distances, essential_true, mask, step: int, config: LossConfig):
    """Total loss over every layer. Returns (loss, dict of detached parts for logging).

    distances [B, N]: squared symmetric epipolar distance of each correspondence under the true
    geometry; essential_true [B, 3, 3].
    """
    lam = config.regression_lambda(step)
    cls_total = outputs["logits"].new_zeros((), dtype=torch.float32)
    reg_total = cls_total.clone()
    for logits, essential in zip(outputs["logits_per_layer"], outputs["E_per_layer"], strict=True):
        cls_total = cls_total + classification_loss(
            logits, distances, mask, config.inlier_threshold
        )
        if lam > 0:
            reg_total = reg_total + regression_loss(essential, essential_true, config)
    total = cls_total + lam * reg_total
    return total, {"classification": cls_total.detach(), "regression": reg_total.detach()}

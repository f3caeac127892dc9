"""SC-Net's inlier logits for pairs read by :mod:`scnet_sfm.inputs`; verify and evaluate share
it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..errors import WeightsError
from ..inputs import PairInput
from ..model.scnet import SCNet
from ..model.weights import default_weights_path, load_weights


def load_model(weights: Path | None, device: torch.device) -> SCNet:
    path = weights or default_weights_path()
    if path is None:
        raise WeightsError("this scnet-sfm build ships no default weights; pass --weights FILE")
    return load_weights(path, device=device)


def predict_logits(model: SCNet, inputs: list[PairInput], device: torch.device) -> list[np.ndarray]:
    """Inlier logits for each pair, scored whole (no match dropped). Returns [M_i] arrays.

    Pairs are sorted by size and padded with a mask within a forward pass; the model is
    invariant to that padding.
    """
    logits: list[np.ndarray | None] = [None] * len(inputs)
    order = sorted(range(len(inputs)), key=lambda i: len(inputs[i].corr))
    longest = max((len(inputs[i].corr) for i in order), default=0)
    corr = torch.zeros(len(order), longest, 4)
    mask = torch.zeros(len(order), longest, dtype=torch.bool)
    for row, index in enumerate(order):
        count = len(inputs[index].corr)
        corr[row, :count] = torch.from_numpy(inputs[index].corr)
        mask[row, :count] = True
    with torch.inference_mode():
        out = model(corr.to(device), mask.to(device))["logits"].float().cpu().numpy()
    for row, index in enumerate(order):
        logits[index] = out[row, : len(inputs[index].corr)]
    return logits

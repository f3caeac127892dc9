"""SC-Net's inlier logits for pairs read by :mod:`scnet_sfm.inputs`; verify and evaluate share
it."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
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

    Each pair is scored alone, unpadded, so that its logits are the same bytes whatever else
    the run scores: in a batch, other kernel shapes and summation orders moved them by 2e-5,
    which reordered near ties in PROSAC's order and changed inliers with ``--batch-size``.
    A pair the network cannot score gets NaN logits (:func:`score_pair`).

    On the CPU the network runs on one thread, for the same reason (another thread count sums
    in another order: one pair's inliers changed between 1 and 2 threads) and because idle
    OpenMP threads spin: on a busy 2-core machine they made a whole ``verify`` 7x slower
    (69 s against 10 s for 45 pairs) by taking the cores from pycolmap's estimation threads.
    """
    with one_cpu_thread(device):
        return [score_pair(model, item.corr, device) for item in inputs]


@contextlib.contextmanager
def one_cpu_thread(device: torch.device) -> Iterator[None]:
    """torch on one CPU thread inside the block when ``device`` is the CPU."""
    if device.type != "cpu":
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def score_pair(model: SCNet, corr: np.ndarray, device: torch.device) -> np.ndarray:
    """[M] logits of one pair's [M, 4] correspondences; NaN where the network fails.

    Absurd but finite input (keypoints at 1e30) overflows inside the network into NaN, and the
    weighted 8-point solver after each layer then fails to converge on CPU. verify does not use
    that E: the pair is left to COLMAP's plain estimation (``decide``) rather than crash.
    """
    with torch.inference_mode():
        try:
            logits = model(torch.from_numpy(corr)[None].to(device))["logits"][0]
        except torch.linalg.LinAlgError:
            return np.full(len(corr), np.nan, dtype=np.float32)
    return logits.float().cpu().numpy()

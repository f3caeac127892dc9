"""Weights files: safetensors with the model config in the metadata, strict key checks.

Loading never executes code (no pickle) and never accepts a partial state dict.
"""

from __future__ import annotations

import json
import shutil
from importlib import resources
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ..errors import WeightsError
from .scnet import SCNet, SCNetConfig

DEFAULT_WEIGHTS = "scnet-small.safetensors"


def save_weights(model: SCNet, path: str | Path, metadata: dict | None = None) -> Path:
    """Write the model's parameters and its config (JSON in the safetensors metadata)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    info = {"config": json.dumps(model.config.to_dict())}
    info.update({k: str(v) for k, v in (metadata or {}).items()})
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    tmp = path.with_suffix(path.suffix + ".tmp")
    save_file(state, str(tmp), metadata=info)
    tmp.replace(path)  # never leave a half-written weights file under the real name
    return path


def read_metadata(path: str | Path) -> dict[str, str]:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as handle:
        return dict(handle.metadata() or {})


def load_weights(path: str | Path, device: str | torch.device = "cpu") -> SCNet:
    """Build the model described in the file and load its parameters strictly."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file not found: {path}")
    try:
        metadata = read_metadata(path)
        state = load_file(str(path), device=str(device))
    except (SafetensorError, OSError, ValueError) as error:
        raise WeightsError(f"{path} is not a readable safetensors weights file ({error})") from None
    if "config" not in metadata:
        raise WeightsError(f"{path} has no SC-Net config in its metadata; not an scnet-sfm file")
    try:
        config = SCNetConfig.from_dict(json.loads(metadata["config"]))
    except ValueError as error:
        raise WeightsError(f"{path}: invalid model config ({error})") from None
    model = SCNet(config)
    mismatch = _architecture_mismatch(model, state)
    if mismatch:
        raise WeightsError(
            f"{path} does not match the SC-Net architecture it declares ({mismatch})"
        )
    non_finite = [key for key, tensor in state.items() if not torch.isfinite(tensor).all()]
    if non_finite:
        # What a diverged training run saves: the network would score every match NaN.
        raise WeightsError(
            f"{path} holds NaN or infinite values in {len(non_finite)} tensor(s) "
            f"({_first_keys(non_finite)}); use weights from before training diverged"
        )
    model.load_state_dict(state, strict=True)
    return model.to(device).eval()


def _architecture_mismatch(model: SCNet, state: dict) -> str:
    """The keys that keep ``state`` from loading into ``model``, named; "" when it loads."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    misshaped = [
        f"{key} {tuple(state[key].shape)} where the model has {tuple(tensor.shape)}"
        for key, tensor in expected.items()
        if key in state and state[key].shape != tensor.shape
    ]
    parts = [
        f"{len(keys)} {kind}: {_first_keys(keys)}"
        for kind, keys in (
            ("missing", missing),
            ("unexpected", unexpected),
            ("mis-shaped", misshaped),
        )
        if keys
    ]
    return "; ".join(parts)


def _first_keys(keys: list[str], shown: int = 3) -> str:
    more = f", ... ({len(keys) - shown} more)" if len(keys) > shown else ""
    return ", ".join(keys[:shown]) + more


def default_weights_path() -> Path | None:
    """The weights shipped inside the package, or None if this build ships none."""
    candidate = resources.files("scnet_sfm.model") / "weights" / DEFAULT_WEIGHTS
    path = Path(str(candidate))
    return path if path.is_file() else None


def install_weights(src: str | Path, dst: str | Path) -> Path:
    """Copy a weights file into place (e.g. the package's), after checking that it loads: a
    file the package could not load is never installed."""
    load_weights(src)
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return dst

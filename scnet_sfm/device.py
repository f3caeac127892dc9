"""The torch device a command runs SC-Net on."""

from __future__ import annotations

import torch

from .config import ConfigError


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto``: CUDA when available, else CPU; ``cuda``: ``cuda:<local_rank>`` (a torchrun
    process's own GPU); also ``cpu`` or ``cuda:<index>``. Asking for CUDA without it is a
    ConfigError."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        name = f"cuda:{local_rank}"
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name} requested but CUDA is not available")
    return device

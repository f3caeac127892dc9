"""The torch device a command runs SC-Net on."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .errors import ConfigError

if TYPE_CHECKING:
    import torch

# The device names options accept, for SC-Net (torch) and for pycolmap's SIFT alike.
DEVICES = ("auto", "cpu", "cuda")


def check_device_name(name: str) -> None:
    """ConfigError unless ``name`` is one of DEVICES."""
    if name not in DEVICES:
        raise ConfigError(f"device must be one of {DEVICES}, got {name!r}")


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto``: CUDA when available, else CPU; ``cuda``: ``cuda:<local_rank>`` (a torchrun
    process's own GPU); also ``cpu`` or ``cuda:<index>``. Asking for CUDA without it is a
    ConfigError."""
    import torch  # here, not at the top: option checks and --help must not load torch

    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        name = f"cuda:{local_rank}"
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name} requested but CUDA is not available")
    return device

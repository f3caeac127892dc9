"""Where a training process runs: alone, or as one rank of a torchrun job, and on which device."""

from __future__ import annotations

import os
from contextlib import nullcontext
from dataclasses import dataclass

import cv2
import torch
import torch.distributed as dist

from ..device import resolve_device
from .config import TrainConfig


@dataclass(frozen=True)
class Runtime:
    """Where this process runs: its rank among world_size and its device."""

    rank: int
    world_size: int
    device: torch.device
    owns_process_group: bool
    previous_threads: tuple[int, int]  # torch's and OpenCV's, restored when training ends

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world_size > 1:
            dist.barrier()


def start_runtime(config: TrainConfig) -> Runtime:
    """Join the torchrun process group when WORLD_SIZE > 1 (gloo on CPU, nccl on CUDA)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(config.device, local_rank)
    previous_threads = (torch.get_num_threads(), cv2.getNumThreads())
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
        cv2.setNumThreads(config.num_threads)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world_size == 1:
        return Runtime(0, 1, device, False, previous_threads)
    owns = not dist.is_initialized()
    if owns:
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Runtime(dist.get_rank(), dist.get_world_size(), device, owns, previous_threads)


def stop_runtime(runtime: Runtime) -> None:
    if runtime.owns_process_group:
        dist.destroy_process_group()
    torch.set_num_threads(runtime.previous_threads[0])
    cv2.setNumThreads(runtime.previous_threads[1])


def autocast_for(runtime: Runtime, config: TrainConfig):
    if runtime.device.type == "cuda" and config.bf16:
        return torch.autocast(device_type="cuda", dtype=torch.bfloat16)
    return nullcontext()

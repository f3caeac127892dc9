"""Which torchrun rank this process is, and the few collectives a split ``verify`` needs.

``torchrun --nproc-per-node N -m scnet_sfm.cli verify db.db`` starts N processes with
``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` and ``LOCAL_WORLD_SIZE`` set. The ranks exchange no
tensors, only a check at the start and a barrier before rank 0 commits, so they always use
gloo (it works beside CUDA and on hosts without it).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import timedelta
from typing import TypeVar

import torch.distributed as dist

from ..errors import ScnetError

T = TypeVar("T")
# Ranks wait at the barrier for the slowest one, which can be hours behind on a big
# collection; gloo's default of 30 minutes would end a healthy run.
_BARRIER_TIMEOUT = timedelta(days=7)


@dataclass(frozen=True)
class Ranks:
    """This process among the processes of one job (one process: rank 0 of 1)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1

    @property
    def is_writer(self) -> bool:
        return self.rank == 0


def current_ranks() -> Ranks:
    """The torchrun environment of this process (rank 0 of 1 outside torchrun)."""
    env = os.environ
    return Ranks(
        int(env.get("RANK", "0")),
        int(env.get("WORLD_SIZE", "1")),
        int(env.get("LOCAL_RANK", "0")),
        int(env.get("LOCAL_WORLD_SIZE", env.get("WORLD_SIZE", "1"))),
    )


@contextlib.contextmanager
def process_group(ranks: Ranks) -> Iterator[None]:
    """Join the job's process group for the block (one already joined is used as it is)."""
    owns = ranks.world_size > 1 and not dist.is_initialized()
    if owns:
        dist.init_process_group("gloo", timeout=_BARRIER_TIMEOUT)
    try:
        yield
    finally:
        if owns:
            dist.destroy_process_group()


def all_succeed(step: Callable[[], T], ranks: Ranks) -> T:
    """Run ``step`` on every rank. Where it raised a ScnetError on any rank, every rank raises
    one, so that all of them stop with the same clear line rather than wait at a barrier."""
    try:
        value, error = step(), None
    except ScnetError as raised:
        value, error = None, raised
    messages: list[str | None] = [None] * ranks.world_size
    dist.all_gather_object(messages, None if error is None else str(error))
    if error is not None:
        raise error
    failed = [(rank, message) for rank, message in enumerate(messages) if message]
    if failed:
        rank, message = failed[0]
        raise ScnetError(f"rank {rank} could not start: {message}")
    return value


def barrier() -> None:
    dist.barrier()

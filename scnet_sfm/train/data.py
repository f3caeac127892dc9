"""The pairs a run trains and validates on, and the batches it reads them in."""

from __future__ import annotations

from functools import partial
from pathlib import Path

from torch.utils.data import DataLoader, DistributedSampler

from ..data.dataset import PairDataset, collate_pairs, synthetic_file
from ..errors import DataError
from .checkpoints import RunPaths
from .config import SYNTHETIC, TrainConfig
from .runtime import Runtime


def split_path(config: TrainConfig, paths: RunPaths, split: str) -> Path:
    """The pairs file of a split; generates synthetic pairs on first use (call on rank 0)."""
    source = getattr(config.data, split)
    if source != SYNTHETIC:
        path = Path(source).expanduser().resolve()
        if not path.is_file():
            raise DataError(f"data.{split}: pairs file not found: {path}")
        return path
    synthetic = config.data.synthetic
    count = synthetic.train_pairs if split == "train" else synthetic.val_pairs
    seed = config.seed if split == "train" else config.seed + 1  # held apart from train
    return synthetic_file(paths.data(split), count, synthetic.pairs, seed)


def epoch_batches(dataset, config: TrainConfig, runtime: Runtime, epoch: int) -> list[list[int]]:
    """This rank's batches of one epoch: a shuffled shard, incomplete last batch dropped, so
    every rank takes the same number of steps."""
    sampler = DistributedSampler(
        dataset, num_replicas=runtime.world_size, rank=runtime.rank, shuffle=True, seed=config.seed
    )
    sampler.set_epoch(epoch)
    indices = list(sampler)
    size = config.batch_size
    return [indices[i : i + size] for i in range(0, len(indices) - size + 1, size)]


def train_loader(dataset, config: TrainConfig, batches: list[list[int]], epoch: int):
    collate = partial(
        collate_pairs,
        max_correspondences=config.data.max_correspondences,
        seed=config.seed,
        epoch=epoch,
    )
    return DataLoader(
        dataset, batch_sampler=batches, collate_fn=collate, num_workers=config.data.num_workers
    )


def val_loader(dataset: PairDataset, batch_size: int) -> DataLoader:
    """Validation batches of similar N (sorted by size) so little compute goes to padding."""
    order = sorted(range(len(dataset)), key=dataset.sizes.__getitem__)
    batches = [order[i : i + batch_size] for i in range(0, len(order), batch_size)]
    return DataLoader(dataset, batch_sampler=batches, collate_fn=collate_pairs)

"""Training: the steps, the learning-rate schedule, periodic validation and checkpoints, on CPU
or GPU, alone or as the ranks of a torchrun job (DistributedDataParallel)."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from ..data.dataset import PairBatch, PairDataset
from ..errors import ConfigError, DataError
from ..model.loss import scnet_loss
from ..model.scnet import SCNet
from .checkpoints import (
    RunPaths,
    append_metrics,
    drop_metrics_after,
    last_metrics,
    latest_checkpoint_step,
    load_checkpoint,
    load_initial_weights,
    prepare_run_dir,
    save_checkpoint,
    write_final_weights,
)
from .config import TrainConfig
from .data import epoch_batches, split_path, train_loader, val_loader
from .runtime import Runtime, autocast_for, start_runtime, stop_runtime
from .validation import format_scores, validate

# Non-finite gradients (a degenerate 8-point eigenproblem) skip the step; this many in a row
# means training has diverged, and going on would only burn time.
MAX_CONSECUTIVE_SKIPS = 20


@dataclass(frozen=True)
class TrainResult:
    """weights_path: the final weights; model: the trained network (this rank's copy, on its
    device); step: steps done; metrics: the last validation."""

    weights_path: Path
    model: SCNet
    step: int
    metrics: dict


def train(config: TrainConfig, output_dir: str | Path, resume: bool = False) -> Path:
    """Train (or resume) a run in ``output_dir``; returns the final weights path."""
    return fit(config, output_dir, resume).weights_path


def fit(config: TrainConfig, output_dir: str | Path, resume: bool = False) -> TrainResult:
    """:func:`train`, also returning the model and the final metrics."""
    runtime = start_runtime(config)
    try:
        return _fit(config, RunPaths.create(output_dir, config), resume, runtime)
    finally:
        stop_runtime(runtime)


def _fit(config: TrainConfig, paths: RunPaths, resume: bool, runtime: Runtime) -> TrainResult:
    prepare_on_main(paths, config, resume, runtime)
    train_set = PairDataset(split_path(config, paths, "train"))
    val_set = PairDataset(split_path(config, paths, "val"))

    torch.manual_seed(config.seed)  # the same initial weights on every rank
    model = SCNet(config.model_config())
    start_step = (latest_checkpoint_step(paths) or 0) if resume else 0
    if config.init_weights is not None and not start_step:
        load_initial_weights(model, config.init_weights)
    model = model.to(runtime.device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    elapsed = 0.0
    if start_step:
        elapsed = load_checkpoint(paths, start_step, model, optimizer, runtime.device)
    if resume and runtime.is_main:
        drop_metrics_after(paths, start_step)  # those steps are about to be trained again
    network = model
    if runtime.world_size > 1:
        device_ids = [runtime.device.index] if runtime.device.type == "cuda" else None
        network = DistributedDataParallel(model, device_ids=device_ids)

    loop = TrainingLoop(config, paths, runtime, model, network, optimizer, elapsed)
    metrics = loop.run(train_set, val_loader(val_set, config.val_batch_size), start_step)
    if runtime.is_main:
        write_final_weights(paths, config, model, runtime, loop.elapsed, metrics)
    runtime.barrier()
    return TrainResult(paths.weights, model, config.steps, metrics)


def prepare_on_main(paths: RunPaths, config: TrainConfig, resume: bool, runtime: Runtime):
    """Rank 0 checks the run directory and writes the data; a user error there is raised on
    every rank (rather than leaving the others waiting at a barrier forever)."""
    failure: Exception | None = None
    if runtime.is_main:
        try:
            prepare_run_dir(paths, config, resume)
            split_path(config, paths, "train")
            split_path(config, paths, "val")
        except (ConfigError, DataError) as error:
            failure = error
    if runtime.world_size > 1:
        message = [None if failure is None else str(failure)]
        dist.broadcast_object_list(message, src=0)  # also the barrier before reading the data
        if message[0] is not None and failure is None:
            raise ConfigError(f"rank 0 could not prepare the run: {message[0]}")
    if failure is not None:
        raise failure


class TrainingLoop:
    """Steps, the learning-rate schedule, periodic validation and checkpoints."""

    def __init__(self, config, paths, runtime, model, network, optimizer, elapsed: float):
        self.config = config
        self.paths = paths
        self.runtime = runtime
        self.model = model  # the bare module: validation and checkpoints
        self.network = network  # what training calls: the DDP wrapper under torchrun
        self.optimizer = optimizer
        self.loss_config = config.loss_config()
        self.elapsed = elapsed
        self.started = time.perf_counter() - elapsed
        self.skipped = 0
        self.consecutive_skips = 0
        self.window: list[dict] = []

    def run(self, train_set: PairDataset, validation: DataLoader, step: int) -> dict:
        config = self.config
        steps_per_epoch = len(epoch_batches(train_set, config, self.runtime, 0))
        if steps_per_epoch == 0:
            raise ConfigError(
                f"{len(train_set)} training pairs give no full batch of {config.batch_size} "
                f"per process on {self.runtime.world_size} process(es)"
            )
        metrics = last_metrics(self.paths) if self.runtime.is_main else {}
        progress = self.progress_bar(step)
        self.started = time.perf_counter() - self.elapsed
        self.model.train()
        while step < config.steps:
            epoch, offset = divmod(step, steps_per_epoch)
            batches = epoch_batches(train_set, config, self.runtime, epoch)[offset:]
            for batch in train_loader(train_set, config, batches, epoch):
                self.step(batch.to(self.runtime.device), step)
                step += 1
                progress.update()
                if step % config.val_interval == 0 or step == config.steps:
                    metrics = self.validate_and_checkpoint(validation, step) or metrics
                    progress.set_postfix(
                        F=f"{metrics.get('f_score_of_means', 0):.3f}", refresh=False
                    )
                if step >= config.steps:
                    break
        progress.close()
        self.elapsed = time.perf_counter() - self.started
        return metrics

    def progress_bar(self, step: int) -> tqdm:
        interactive = sys.stderr.isatty()
        return tqdm(
            total=self.config.steps,
            initial=step,
            disable=not self.runtime.is_main,
            mininterval=1.0 if interactive else 60.0,  # a log file gets a line a minute
            dynamic_ncols=True,
            desc="train",
        )

    def step(self, batch: PairBatch, step: int) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = self.config.lr_at(step)
        with autocast_for(self.runtime, self.config):
            outputs = self.network(batch.corr, batch.mask)
        loss, parts = scnet_loss(
            outputs, batch.distances, batch.E, batch.mask, step, self.loss_config
        )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        # Gradients are already averaged over ranks here, so every rank takes the same branch.
        norm = torch.nn.utils.clip_grad_norm_(
            self.model.parameters(), self.config.grad_clip_norm or math.inf
        )
        if not torch.isfinite(norm):
            self.skip_step(step)
            return
        self.consecutive_skips = 0
        self.optimizer.step()
        self.window.append(
            {
                "loss": loss.item(),
                "classification": parts["classification"].item(),
                "regression": parts["regression"].item(),
            }
        )

    def skip_step(self, step: int) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        self.skipped += 1
        self.consecutive_skips += 1
        if self.consecutive_skips >= MAX_CONSECUTIVE_SKIPS:
            raise RuntimeError(
                f"training diverged: {self.consecutive_skips} steps in a row with non-finite "
                f"gradients (up to step {step})"
            )

    def validate_and_checkpoint(self, validation: DataLoader, step: int) -> dict | None:
        """Rank 0 validates and writes while the others wait; returns rank 0's metrics."""
        row = None
        if self.runtime.is_main:
            scores = validate(self.model, validation, self.runtime, self.config, step)
            self.elapsed = time.perf_counter() - self.started  # training and validation time
            row = {
                "step": step,
                "elapsed_s": round(self.elapsed, 1),
                "lr": self.config.lr_at(step - 1),
                "lambda": self.loss_config.regression_lambda(step - 1),
                **self.train_summary(),
                "skipped_steps": self.skipped,
                **scores,
            }
            append_metrics(self.paths, row)
            save_checkpoint(
                self.paths,
                self.model,
                self.optimizer,
                step,
                self.elapsed,
                self.config.keep_checkpoints,
            )
            tqdm.write(format_metrics(row))
        self.window = []
        self.runtime.barrier()
        return row

    def train_summary(self) -> dict:
        if not self.window:
            return {}
        keys = self.window[0].keys()
        return {f"train_{k}": float(np.mean([w[k] for w in self.window])) for k in keys}


def format_metrics(row: dict) -> str:
    return (
        f"step {row['step']}: train loss {row.get('train_loss', float('nan')):.4f}, "
        f"{format_scores(row)} ({row['elapsed_s']:.0f} s)"
    )

"""Train SC-Net on pairs files (real or synthetic), on CPU or GPU, alone or under torchrun.

    python -m scnet_sfm.train CONFIG.yaml OUTPUT_DIR [--resume] [--set key=value ...]
    torchrun --nproc_per_node 4 -m scnet_sfm.train CONFIG.yaml OUTPUT_DIR

Schedule. The paper (Implement Details) trains 500k steps with Adam, "an initial learning rate
of 1e-4, decaying by a factor of 9.6e-5 over the first 80k steps", and lambda going from 0 to
0.5 after 20k steps. We read the decay as an absolute amount: the learning rate falls linearly
by 9.6e-5, from 1e-4 to 4e-6, over the first 80k / 500k = 16% of the run and stays at 4e-6
after. A multiplicative reading (1e-4 * 9.6e-5, or (1 - 9.6e-5) per step) would end near 1e-8
and freeze the remaining 420k steps, which the paper's long schedule would not do. For runs of
another length both points scale with the run: ``lr_decay_fraction`` (0.16) and
``regression_start_fraction`` (0.04) of ``steps``.

Output directory (only rank 0 writes)::

    config.yaml                           the run's TrainConfig; --resume requires the same one
    metrics.jsonl                         one JSON object per validation
    checkpoints/step_<step>.safetensors   weights (scnet_sfm.model.weights format)
    checkpoints/step_<step>.pt            optimizer state, step, elapsed time (torch.save,
                                          read back with weights_only=True)
    data/train.h5, data/val.h5            generated pairs when data.train / data.val is
                                          "synthetic" (a different seed stream for each)
    weights.safetensors                   final weights, with training metadata

Validation on the held-apart split, every ``val_interval`` steps and at the end:

- precision, recall: per pair, of ``logits > 0`` against the labels ``distance < 1e-4``
  (a pair with no predicted or no true inlier counts 0), averaged over pairs; f1 is
  ``2PR / (P + R)`` of the averages.
- pose (OANet's protocol): the model's weighted 8-point E, decomposed by ``cv2.recoverPose``
  on the correspondences with ``logits > 0`` (fewer than 5 is a failure: 180 and 90 degrees);
  err_R is the angle of ``R_est R_true^T``, err_t the angle between the translation directions
  up to sign. ``map5`` is the fraction of pairs with ``max(err_R, err_t) < 5`` degrees, ``map10``
  the mean of those fractions at 5 and 10, ``map20`` the mean at 5, 10, 15 and 20 (OANet's
  ``mAP@20``, a coarse area under the accuracy curve).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from .config import apply_overrides, from_mapping, load_yaml
from .data.dataset import PairBatch, PairDataset, collate_pairs, synthetic_file
from .data.synthetic import SyntheticDatasetOptions
from .device import resolve_device
from .errors import ConfigError, DataError, WeightsError
from .model.loss import LossConfig, scnet_loss
from .model.scnet import SCNet, SCNetConfig
from .model.weights import load_weights, save_weights

SYNTHETIC = "synthetic"
POSE_THRESHOLDS_DEG = (5, 10, 15, 20)
# Non-finite gradients (a degenerate 8-point eigenproblem) skip the step; this many in a row
# means training has diverged, and going on would only burn time.
MAX_CONSECUTIVE_SKIPS = 20

# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SyntheticDataConfig:
    """Generated pairs, used for a split whose path is "synthetic".

    Attributes:
        train_pairs: pairs in data/train.h5 (cycled through in epochs).
        val_pairs: pairs in data/val.h5.
        pairs: per-pair ranges of the generator.
    """

    train_pairs: int = 10_000
    val_pairs: int = 256
    pairs: SyntheticDatasetOptions = field(default_factory=SyntheticDatasetOptions)


@dataclass(frozen=True)
class DataConfig:
    """Where the pairs come from.

    Attributes:
        train: a pairs file (scnet_sfm.data.dataset layout) or "synthetic".
        val: a pairs file or "synthetic"; held apart from train.
        synthetic: generator settings for the "synthetic" splits.
        max_correspondences: training pairs above this N are randomly subsampled to it
            (the paper's 2000 cap; None keeps all). Validation always uses every one.
        num_workers: DataLoader worker processes (0 reads in the training process).
    """

    train: str = SYNTHETIC
    val: str = SYNTHETIC
    synthetic: SyntheticDataConfig = field(default_factory=SyntheticDataConfig)
    max_correspondences: int | None = 2000
    num_workers: int = 0


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Unknown keys are rejected (``TrainConfig.from_dict``).

    Attributes:
        model: a preset name ("small", "paper") or SCNetConfig fields.
        loss: loss options; ``loss.regression_start_step`` is used only when
            ``regression_start_fraction`` is None.
        data: training and validation pairs.
        batch_size: pairs per step and per process (under torchrun the global batch is
            batch_size * world size).
        val_batch_size: pairs per validation forward pass.
        steps: optimizer steps of the whole run.
        lr: initial Adam learning rate (paper: 1e-4).
        lr_final: learning rate at the end of the decay (paper reading: 1e-4 - 9.6e-5).
        lr_decay_fraction: share of ``steps`` over which lr falls linearly to lr_final
            (paper: 80k of 500k).
        regression_start_fraction: share of ``steps`` after which lambda switches on (paper:
            20k of 500k); None uses ``loss.regression_start_step`` as given.
        grad_clip_norm: clip the global gradient norm to this (None: no clipping, as the paper).
        val_interval: steps between validations and checkpoints.
        keep_checkpoints: most recent checkpoints kept on disk.
        checkpoint_dir: checkpoint folder, relative to the output directory unless absolute.
        seed: model initialization, data order, subsampling and synthetic data.
        num_threads: torch (and OpenCV) CPU threads per process; None leaves the default.
        device: "auto" (CUDA if available), "cpu", "cuda" or "cuda:<index>".
        bf16: bfloat16 autocast on CUDA (the 8-point solve stays fp32); ignored on CPU.
        init_weights: start a new run from these weights (scnet_sfm.model.weights format,
            loaded strictly; their architecture must be the config's model) instead of a
            random initialization, e.g. to fine-tune the shipped weights. None: random.
            A resumed run continues from its checkpoint either way.
    """

    model: str | SCNetConfig = "small"
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    batch_size: int = 8
    val_batch_size: int = 16
    steps: int = 2500
    lr: float = 1e-4
    lr_final: float = 4e-6
    lr_decay_fraction: float = 0.16
    regression_start_fraction: float | None = 0.04
    grad_clip_norm: float | None = None
    val_interval: int = 250
    keep_checkpoints: int = 2
    checkpoint_dir: str = "checkpoints"
    seed: int = 0
    num_threads: int | None = None
    device: str = "auto"
    bf16: bool = True
    init_weights: Path | None = None

    def __post_init__(self) -> None:
        if isinstance(self.model, dict):
            object.__setattr__(self, "model", SCNetConfig.from_dict(self.model))
        elif isinstance(self.model, str):
            SCNetConfig.preset(self.model)  # raises ConfigError for an unknown name
        elif not isinstance(self.model, SCNetConfig):
            raise ConfigError(f"model must be a preset name or a mapping, got {self.model!r}")
        for name in ("batch_size", "val_batch_size", "steps", "val_interval", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("lr_decay_fraction", "regression_start_fraction"):
            value = getattr(self, name)
            if value is not None and not 0 <= value <= 1:
                raise ConfigError(f"{name} must be within [0, 1], got {value}")
        if not 0 < self.lr_final <= self.lr:
            raise ConfigError(
                f"need 0 < lr_final <= lr, got lr {self.lr}, lr_final {self.lr_final}"
            )
        if self.device != "auto" and not self.device.startswith(("cpu", "cuda")):
            raise ConfigError(f"device must be auto, cpu or cuda[:index], got {self.device!r}")

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        return from_mapping(cls, values)

    @classmethod
    def from_yaml(cls, path: str | Path, overrides: list[str] | None = None) -> TrainConfig:
        return cls.from_dict(apply_overrides(load_yaml(path), overrides or []))

    def to_dict(self) -> dict:
        return _plain_data(dataclasses.asdict(self))

    def model_config(self) -> SCNetConfig:
        return SCNetConfig.preset(self.model) if isinstance(self.model, str) else self.model

    def loss_config(self) -> LossConfig:
        """The loss options with lambda's start step scaled to the run."""
        if self.regression_start_fraction is None:
            return self.loss
        start = round(self.regression_start_fraction * self.steps)
        return dataclasses.replace(self.loss, regression_start_step=start)

    def lr_at(self, step: int) -> float:
        """Linear decay from lr to lr_final over the first lr_decay_fraction of the run."""
        decay_steps = self.lr_decay_fraction * self.steps
        progress = 1.0 if decay_steps == 0 else min(step / decay_steps, 1.0)
        return self.lr + (self.lr_final - self.lr) * progress


def _plain_data(value):
    """Tuples to lists and paths to strings, recursively, so safe YAML and JSON can hold the
    config."""
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {k: _plain_data(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain_data(v) for v in value]
    return value


# --------------------------------------------------------------------------------------------
# Processes and devices
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Output directory, data and checkpoints
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunPaths:
    root: Path
    checkpoints: Path

    @classmethod
    def create(cls, output_dir: str | Path, config: TrainConfig) -> RunPaths:
        root = Path(output_dir).expanduser().resolve()
        checkpoints = Path(config.checkpoint_dir).expanduser()
        return cls(root, checkpoints if checkpoints.is_absolute() else root / checkpoints)

    @property
    def config(self) -> Path:
        return self.root / "config.yaml"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.jsonl"

    @property
    def weights(self) -> Path:
        return self.root / "weights.safetensors"

    def data(self, split: str) -> Path:
        return self.root / "data" / f"{split}.h5"


def prepare_run_dir(paths: RunPaths, config: TrainConfig, resume: bool) -> None:
    """Write config.yaml for a new run; on resume, insist the config is the saved one."""
    if paths.config.exists():
        if not resume:
            raise ConfigError(f"{paths.root} already holds a run; resume it or use another dir")
        saved = TrainConfig.from_dict(load_yaml(paths.config))
        if saved != config:
            raise ConfigError(f"config differs from the one saved in {paths.config}")
        return
    paths.root.mkdir(parents=True, exist_ok=True)
    paths.config.write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))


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


def describe_data(config: TrainConfig) -> str:
    data = config.data
    if SYNTHETIC not in (data.train, data.val):
        return f"train {data.train}, val {data.val}"
    synthetic = data.synthetic
    return json.dumps(
        {
            "train": data.train,
            "val": data.val,
            "synthetic": _plain_data(dataclasses.asdict(synthetic)),
            "seed": config.seed,
        }
    )


def checkpoint_paths(paths: RunPaths, step: int) -> tuple[Path, Path]:
    stem = paths.checkpoints / f"step_{step:07d}"
    return stem.with_suffix(".safetensors"), stem.with_suffix(".pt")


def latest_checkpoint_step(paths: RunPaths) -> int | None:
    """The last step whose weights and optimizer state were both written."""
    steps = []
    for state in paths.checkpoints.glob("step_*.pt"):
        step = int(state.stem.removeprefix("step_"))
        if checkpoint_paths(paths, step)[0].is_file():
            steps.append(step)
    return max(steps, default=None)


def save_checkpoint(paths: RunPaths, model: SCNet, optimizer, step: int, elapsed: float, keep):
    weights, state = checkpoint_paths(paths, step)
    save_weights(model, weights, metadata={"step": step})
    tmp = state.with_suffix(".pt.tmp")
    torch.save({"optimizer": optimizer.state_dict(), "step": step, "elapsed_s": elapsed}, tmp)
    tmp.replace(state)  # the .pt marks the checkpoint complete, so it is written last
    for old in sorted(paths.checkpoints.glob("step_*.pt"))[:-keep]:
        old.unlink()
        old.with_suffix(".safetensors").unlink(missing_ok=True)


def load_initial_weights(model: SCNet, path: Path) -> None:
    """Copy the parameters of a weights file into ``model`` (config.init_weights)."""
    initial = load_weights(path)
    if initial.config != model.config:
        raise WeightsError(f"init_weights {path} holds another architecture than the model")
    model.load_state_dict(initial.state_dict())


def load_checkpoint(paths: RunPaths, step: int, model: SCNet, optimizer, device) -> float:
    """Restore weights and optimizer state; returns the elapsed training seconds so far."""
    weights, state = checkpoint_paths(paths, step)
    restored = load_weights(weights)
    if restored.config != model.config:
        raise WeightsError(f"{weights} holds another architecture than the config's model")
    model.load_state_dict(restored.state_dict())
    saved = torch.load(state, map_location=device, weights_only=True)
    optimizer.load_state_dict(saved["optimizer"])
    return float(saved["elapsed_s"])


def append_metrics(paths: RunPaths, row: dict) -> None:
    with paths.metrics.open("a") as handle:
        handle.write(json.dumps(row) + "\n")


def drop_metrics_after(paths: RunPaths, step: int) -> None:
    """Forget validations newer than the checkpoint a run resumes from."""
    if not paths.metrics.is_file():
        return
    lines = paths.metrics.read_text().splitlines(keepends=True)
    kept = [line for line in lines if json.loads(line)["step"] <= step]
    if len(kept) < len(lines):
        paths.metrics.write_text("".join(kept))


def last_metrics(paths: RunPaths) -> dict:
    if not paths.metrics.is_file():
        return {}
    lines = paths.metrics.read_text().splitlines()
    return json.loads(lines[-1]) if lines else {}


# --------------------------------------------------------------------------------------------
# Loaders
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Validation metrics
# --------------------------------------------------------------------------------------------


def rotation_error_deg(estimate: np.ndarray, truth: np.ndarray) -> float:
    cos = (np.trace(estimate @ truth.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error_deg(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Angle between directions up to sign (the scale and sign of t are not observable)."""
    cos = abs(estimate @ truth) / max(np.linalg.norm(estimate) * np.linalg.norm(truth), 1e-15)
    return float(np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))))


def pose_errors(essential, corr, inliers, rotation, translation) -> tuple[float, float]:
    """(err_R, err_t) in degrees of the pose recovered from E on the predicted inliers."""
    if inliers.sum() < 5:
        return 180.0, 90.0
    points1 = np.ascontiguousarray(corr[inliers, :2], dtype=np.float64)
    points2 = np.ascontiguousarray(corr[inliers, 2:], dtype=np.float64)
    _, estimate_r, estimate_t, _ = cv2.recoverPose(essential.astype(np.float64), points1, points2)
    return (
        rotation_error_deg(estimate_r, rotation),
        translation_error_deg(estimate_t.ravel(), translation),
    )


def pose_map(errors: np.ndarray) -> dict[str, float]:
    """OANet's mAP from per-pair max(err_R, err_t): map<T> = mean accuracy at 5..T degrees."""
    accuracy = [float((errors < t).mean()) for t in POSE_THRESHOLDS_DEG]
    return {f"map{t}": float(np.mean(accuracy[: i + 1])) for i, t in enumerate(POSE_THRESHOLDS_DEG)}


def classification_counts(logits, distances, mask, threshold: float) -> np.ndarray:
    """Per pair [true positives, predicted positives, labelled positives]. [B, 3]."""
    predicted = (logits > 0) & mask
    labels = (distances < threshold) & mask
    return (
        torch.stack([(predicted & labels).sum(-1), predicted.sum(-1), labels.sum(-1)], dim=-1)
        .cpu()
        .numpy()
    )


@torch.no_grad()
def evaluate(model: SCNet, loader: DataLoader, runtime, config: TrainConfig, step: int) -> dict:
    """Validation loss, precision / recall / F and pose mAP (see the module docstring)."""
    model.eval()
    loss_config = config.loss_config()
    counts, errors, losses, weights = [], [], [], []
    for batch in loader:
        batch = batch.to(runtime.device)
        with autocast_for(runtime, config):
            outputs = model(batch.corr, batch.mask)
        loss, _ = scnet_loss(outputs, batch.distances, batch.E, batch.mask, step, loss_config)
        losses.append(loss.item())
        weights.append(len(batch.corr))
        counts.append(
            classification_counts(
                outputs["logits"].float(),
                batch.distances,
                batch.mask,
                loss_config.inlier_threshold,
            )
        )
        errors.extend(batch_pose_errors(outputs, batch))
    model.train()
    return summarize(np.concatenate(counts), np.array(errors), np.average(losses, weights=weights))


def batch_pose_errors(outputs: dict, batch: PairBatch) -> list[float]:
    essentials = outputs["E"].double().cpu().numpy()
    inliers = ((outputs["logits"] > 0) & batch.mask).cpu().numpy()
    corr, mask = batch.corr.cpu().numpy(), batch.mask.cpu().numpy()
    rotations, translations = batch.R.double().cpu().numpy(), batch.t.double().cpu().numpy()
    result = []
    for i in range(len(corr)):
        real = mask[i]
        err_r, err_t = pose_errors(
            essentials[i], corr[i][real], inliers[i][real], rotations[i], translations[i]
        )
        result.append(max(err_r, err_t))
    return result


def summarize(counts: np.ndarray, errors: np.ndarray, loss: float) -> dict:
    true_positive, predicted, labelled = counts.T.astype(float)
    precision = float(np.mean(true_positive / np.maximum(predicted, 1)))
    recall = float(np.mean(true_positive / np.maximum(labelled, 1)))
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        "val_loss": float(loss),
        "precision": precision,
        "recall": recall,
        "f1": f1,
        **pose_map(errors),
        "median_pose_error_deg": float(np.median(errors)),
    }


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainResult:
    """weights_path: the final weights; model: the trained network (this rank's copy, on its
    device); step: steps done; metrics: the last validation."""

    weights_path: Path
    model: SCNet
    step: int
    metrics: dict


def validate_weights(config: TrainConfig, weights: str | Path) -> dict:
    """Validation metrics of a weights file on ``config.data.val`` (a pairs file), as a run
    reports them: e.g. the initial weights of a fine-tuning run, drawn at step 0."""
    runtime = start_runtime(config)
    try:
        model = load_weights(weights, runtime.device)
        loader = val_loader(PairDataset(config.data.val), config.val_batch_size)
        return evaluate(model, loader, runtime, config, step=0)
    finally:
        stop_runtime(runtime)


def plot_training_curves(metrics: Path, initial: dict, path: Path, val_label: str) -> Path:
    """Training and validation loss, validation P / R / F and pose mAP against the step, from a
    run's metrics.jsonl (``initial``: the starting weights' validation, drawn at step 0)."""
    from matplotlib.figure import Figure

    lines = Path(metrics).read_text().splitlines()
    rows = [{"step": 0, **initial}] + [json.loads(line) for line in lines]
    steps = [row["step"] for row in rows]
    figure = Figure(figsize=(10, 4), layout="constrained")
    loss, scores = figure.subplots(1, 2)
    trained = [row for row in rows if "train_loss" in row]
    loss.plot([r["step"] for r in trained], [r["train_loss"] for r in trained], label="train")
    loss.plot(steps, [row["val_loss"] for row in rows], "o-", label=f"val ({val_label})")
    loss.set(xlabel="step", ylabel="loss")
    for key in ("precision", "recall", "f1", "map5", "map20"):
        scores.plot(steps, [row[key] for row in rows], "o-", label=key)
    scores.set(xlabel="step", ylabel=f"validation ({val_label})", ylim=(0, 1))
    for axes in (loss, scores):
        axes.grid(alpha=0.3)
        axes.legend(fontsize="small")
    figure.savefig(path, dpi=120)
    return Path(path)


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
                    progress.set_postfix(f1=f"{metrics.get('f1', 0):.3f}", refresh=False)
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
            scores = evaluate(self.model, validation, self.runtime, self.config, step)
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


def format_scores(row: dict) -> str:
    """The validation scores of a metrics row, on one line."""
    return (
        f"val loss {row['val_loss']:.4f}, P {row['precision']:.3f} R {row['recall']:.3f} "
        f"F {row['f1']:.3f}, mAP@5 {row['map5']:.3f} mAP@20 {row['map20']:.3f}"
    )


def write_final_weights(paths, config, model, runtime, elapsed: float, metrics: dict) -> Path:
    """The run's result: weights plus what produced them and how well they validate."""
    metadata = {
        "steps": config.steps,
        "wall_time_s": round(elapsed, 1),
        "world_size": runtime.world_size,
        "batch_size": config.batch_size,
        "data": describe_data(config),
        "train_config": json.dumps(config.to_dict()),
    }
    for key in ("precision", "recall", "f1", "map5", "map10", "map20"):
        if key in metrics:
            metadata[f"val_{key}"] = round(metrics[key], 4)
    return save_weights(model, paths.weights, metadata=metadata)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------

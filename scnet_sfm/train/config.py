"""The configuration of a training run: ``TrainConfig`` and its sections, read from YAML.

Schedule. The paper (Implement Details) trains 500k steps with Adam, "an initial learning rate
of 1e-4, decaying by a factor of 9.6e-5 over the first 80k steps", and lambda going from 0 to
0.5 after 20k steps. ConvMatch, the baseline the paper builds on, uses the same 1e-4 and the
same 80k steps and halves the rate at 80k; that is the default reading here
(``lr_schedule: step``: lr times ``lr_decay_factor`` from ``lr_decay_fraction`` of the run
on). The other reading, ``lr_schedule: linear``, takes the decay as an absolute amount: the
rate falls linearly from 1e-4 to ``lr_final`` = 4e-6 over ``lr_decay_fraction`` of the run and
stays there, which spends the remaining 84 % of the paper's run at 4 % of the rate; the
shipped weights' configs use it over the whole run (docs/training.md). For runs of another
length the points scale with the run: ``lr_decay_fraction`` (0.16) and
``regression_start_fraction`` (0.04) of ``steps``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from ..config import apply_overrides, from_mapping, load_yaml, plain
from ..data.synthetic import SyntheticDatasetOptions
from ..errors import ConfigError
from ..model.loss import LossConfig
from ..model.scnet import SCNetConfig

SYNTHETIC = "synthetic"
LR_SCHEDULES = ("step", "linear")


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
        lr_schedule: ``step`` (ConvMatch: lr times lr_decay_factor once lr_decay_fraction of
            the run is done) or ``linear`` (lr falls linearly to lr_final over
            lr_decay_fraction of the run, then stays).
        lr_decay_factor: the step schedule's factor (ConvMatch: 0.5).
        lr_final: the linear schedule's final rate (the absolute reading: 1e-4 - 9.6e-5).
        lr_decay_fraction: where the step falls, or how long the linear decay lasts (paper:
            80k of 500k).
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
    lr_schedule: str = "step"
    lr_decay_factor: float = 0.5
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
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(
                f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}"
            )
        if not 0 < self.lr_final <= self.lr:
            raise ConfigError(
                f"need 0 < lr_final <= lr, got lr {self.lr}, lr_final {self.lr_final}"
            )
        if not 0 < self.lr_decay_factor <= 1:
            raise ConfigError(f"lr_decay_factor must be in (0, 1], got {self.lr_decay_factor}")
        if self.device != "auto" and not self.device.startswith(("cpu", "cuda")):
            raise ConfigError(f"device must be auto, cpu or cuda[:index], got {self.device!r}")

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        return from_mapping(cls, values)

    @classmethod
    def from_yaml(cls, path: str | Path, overrides: list[str] | None = None) -> TrainConfig:
        return cls.from_dict(apply_overrides(load_yaml(path), overrides or []))

    @classmethod
    def for_fine_tuning(cls, path: str | Path, overrides: list[str] | None = None) -> TrainConfig:
        """A config that continues from weights: one without ``init_weights`` is refused."""
        config = cls.from_yaml(path, overrides)
        if config.init_weights is None:
            raise ConfigError(f"{path} names no init_weights to fine-tune")
        return config

    def to_dict(self) -> dict:
        return plain(self)

    def model_config(self) -> SCNetConfig:
        return SCNetConfig.preset(self.model) if isinstance(self.model, str) else self.model

    def loss_config(self) -> LossConfig:
        """The loss options with lambda's start step scaled to the run."""
        if self.regression_start_fraction is None:
            return self.loss
        start = round(self.regression_start_fraction * self.steps)
        return dataclasses.replace(self.loss, regression_start_step=start)

    def lr_at(self, step: int) -> float:
        """The learning rate of ``step`` under ``lr_schedule`` (see the module docstring)."""
        decay_steps = self.lr_decay_fraction * self.steps
        if self.lr_schedule == "step":
            return self.lr * (self.lr_decay_factor if step >= decay_steps else 1.0)
        progress = 1.0 if decay_steps == 0 else min(step / decay_steps, 1.0)
        return self.lr + (self.lr_final - self.lr) * progress


def describe_data(config: TrainConfig) -> str:
    """What a run trains and validates on, for its weights' metadata."""
    data = config.data
    if SYNTHETIC not in (data.train, data.val):
        return f"train {data.train}, val {data.val}"
    synthetic = data.synthetic
    return json.dumps(
        {
            "train": data.train,
            "val": data.val,
            "synthetic": plain(synthetic),
            "seed": config.seed,
        }
    )

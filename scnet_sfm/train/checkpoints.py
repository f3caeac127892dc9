"""A run's output directory (only rank 0 writes)::

config.yaml                           the run's TrainConfig; --resume requires the same one
metrics.jsonl                         one JSON object per validation
checkpoints/step_<step>.safetensors   weights (scnet_sfm.model.weights format)
checkpoints/step_<step>.pt            optimizer state, step, elapsed time (torch.save,
                                      read back with weights_only=True)
data/train.h5, data/val.h5            generated pairs when data.train / data.val is
                                      "synthetic" (a different seed stream for each)
weights.safetensors                   final weights, with training metadata
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
import yaml

from ..config import load_yaml
from ..errors import ConfigError, WeightsError
from ..model.scnet import SCNet
from ..model.weights import load_weights, save_weights
from .config import TrainConfig, describe_data

_LEGACY_KEYS = {"f1": "f_score_of_means"}  # validation keys of earlier versions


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


def checkpoint_paths(paths: RunPaths, step: int) -> tuple[Path, Path]:
    stem = paths.checkpoints / f"step_{step:07d}"
    return stem.with_suffix(".safetensors"), stem.with_suffix(".pt")


def weights_label(path: Path) -> str:
    """A weights file's name in a comparison table: its stem, with the run folder before a
    checkpoint's (in the default checkpoint folder), since every run names its checkpoints
    the same way."""
    if path.parent.name == TrainConfig.checkpoint_dir:
        return f"{path.parents[1].name}-{path.stem}"
    return path.stem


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


def metrics_row(line: str) -> dict:
    """One metrics.jsonl row, with the keys of runs written before today's names renamed (so
    that a resumed old run still plots)."""
    return {_LEGACY_KEYS.get(key, key): value for key, value in json.loads(line).items()}


def last_metrics(paths: RunPaths) -> dict:
    if not paths.metrics.is_file():
        return {}
    lines = paths.metrics.read_text().splitlines()
    return metrics_row(lines[-1]) if lines else {}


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
    for key in ("precision", "recall", "f_score_of_means", "map5", "map10", "map20"):
        if key in metrics:
            metadata[f"val_{key}"] = round(metrics[key], 4)
    return save_weights(model, paths.weights, metadata=metadata)

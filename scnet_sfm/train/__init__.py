"""Train SC-Net on pairs files (real or synthetic), on CPU or GPU, alone or under torchrun.

From the command line::

    scnet-sfm train CONFIG.yaml OUTPUT_DIR [--resume] [key=value ...]
    torchrun --nproc_per_node 4 -m scnet_sfm.cli train CONFIG.yaml OUTPUT_DIR

or ``train(TrainConfig.from_yaml(path), output_dir)``.

- ``config``: ``TrainConfig`` and its sections, the learning-rate schedule;
- ``loop``: ``train`` / ``fit``, the training loop and DDP;
- ``validation``: ``validate`` (and ``validate_weights`` of a weights file);
- ``checkpoints``: the output directory, checkpoints and the metrics file;
- ``data``: the pairs files and their batches;
- ``runtime``: the process's rank and device.
"""

from .checkpoints import RunPaths
from .config import SYNTHETIC, DataConfig, SyntheticDataConfig, TrainConfig
from .loop import TrainResult, fit, train
from .validation import format_scores, plot_training_curves, validate, validate_weights

__all__ = [
    "SYNTHETIC",
    "DataConfig",
    "RunPaths",
    "SyntheticDataConfig",
    "TrainConfig",
    "TrainResult",
    "fit",
    "format_scores",
    "plot_training_curves",
    "train",
    "validate",
    "validate_weights",
]

"""What the pycolmap stages (extract, match, reconstruct) share: device choice, COLMAP's log,
its errors, progress lines and bars, option checks."""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Iterator

import pycolmap

from .errors import ConfigError, MappingError


def check_positive(options: object, *names: str) -> None:
    for name in names:
        if getattr(options, name) < 1:
            raise ConfigError(f"{name} must be at least 1, got {getattr(options, name)}")


def pycolmap_device(name: str) -> pycolmap.Device:
    # pycolmap only fails a check without saying why when asked for CUDA it was built without.
    if name == "cuda" and not pycolmap.has_cuda:
        raise MappingError(
            "device cuda: this pycolmap is built without CUDA; use device auto (CUDA where each "
            "stage's library has it) or cpu, or install a CUDA build of pycolmap"
        )
    return getattr(pycolmap.Device, name)


def note(enabled: bool, message: str) -> None:
    """A progress line on stderr (stdout carries the summary and --json)."""
    if enabled:
        from tqdm import tqdm

        tqdm.write(message, file=sys.stderr)


@contextlib.contextmanager
def colmap_errors(stage: str) -> Iterator[None]:
    # pycolmap reports bad input (an unreadable database, a failed check) as RuntimeError.
    try:
        yield
    except RuntimeError as error:
        raise MappingError(f"{stage} failed: {error}") from error


def chunks(items: list, count: int = 20) -> list[list]:
    """``items`` in at most ``count`` runs of at least 16, for stages that pycolmap runs in
    one call: a progress bar advances per run (each call sets up its threads or GPU again)."""
    size = max(16, math.ceil(len(items) / count))
    return [items[start : start + size] for start in range(0, len(items), size)]


def progress_bar(total: int, enabled: bool, desc: str, unit: str):
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc, disable=not enabled, leave=False)


@contextlib.contextmanager
def quiet_colmap(quiet: bool = False) -> Iterator[None]:
    """Hide COLMAP's INFO log while the stages run: the reports and progress bars say it.
    ``quiet`` (``--quiet``) hides its warnings too, Ceres' among them (Ceres logs through
    COLMAP's glog)."""
    previous = pycolmap.logging.minloglevel
    level = pycolmap.logging.Level.ERROR if quiet else pycolmap.logging.Level.WARNING
    pycolmap.logging.minloglevel = level.value
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous

"""What the pycolmap stages (extract, match, reconstruct) share: device choice, COLMAP's log,
its errors, progress lines, option checks."""

from __future__ import annotations

import contextlib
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


@contextlib.contextmanager
def quiet_colmap() -> Iterator[None]:
    """Hide COLMAP's INFO log while the stages run: the reports and progress bars say it."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = pycolmap.logging.Level.WARNING.value
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous

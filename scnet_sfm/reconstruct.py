"""Stage 4: sparse models from a verified database with pycolmap's incremental or global mapper.

``reconstruct(database, images, output)`` writes the models as ``output/0``, ``output/1``, ...
and keeps existing ones unless asked to map again.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pycolmap

from . import colmap
from .errors import ConfigError, DatabaseError, MappingError
from .stages import colmap_errors, note, progress_bar, quiet_colmap

if TYPE_CHECKING:
    from .viz import Recording

MAPPERS = ("incremental", "global")
_MODEL_FILES = ("cameras", "images", "points3D")


@dataclass(frozen=True)
class ReconstructOptions:
    """Mapping options (pycolmap's defaults unless noted).

    Attributes:
        mapper: incremental (COLMAP's mapper) or global (pycolmap's global mapper, GLOMAP).
        multiple_models: keep mapping the images left over into further models.
        min_model_size: a model after the first is kept only with at least this many images;
            None leaves each mapper's own (incremental 10, global 3). A small collection
            loses its later models to the incremental mapper's 10 (the README's tip).
        refine_intrinsics: refine focal length and distortion in bundle adjustment; turn off
            for known intrinsics (``ExtractionOptions.camera_params``).
        num_threads: CPU threads; -1 uses all.
        random_seed: fixed so that a re-run maps the same model (-1 seeds from the clock).
    """

    mapper: str = "incremental"
    multiple_models: bool = True
    min_model_size: int | None = None
    refine_intrinsics: bool = True
    num_threads: int = -1
    random_seed: int = 0

    def __post_init__(self) -> None:
        if self.mapper not in MAPPERS:
            raise ConfigError(f"mapper must be one of {MAPPERS}, got {self.mapper!r}")
        if self.min_model_size is not None and self.min_model_size < 2:
            raise ConfigError(f"min_model_size must be at least 2, got {self.min_model_size}")

    def incremental_options(self) -> pycolmap.IncrementalPipelineOptions:
        options = pycolmap.IncrementalPipelineOptions()
        self._set_model_options(options)
        options.num_threads = self.num_threads
        options.random_seed = self.random_seed
        options.ba_refine_focal_length = self.refine_intrinsics
        options.ba_refine_extra_params = self.refine_intrinsics
        options.mapper.abs_pose_refine_focal_length = self.refine_intrinsics
        options.mapper.abs_pose_refine_extra_params = self.refine_intrinsics
        return options

    def global_options(self) -> pycolmap.GlobalPipelineOptions:
        options = pycolmap.GlobalPipelineOptions()
        self._set_model_options(options)
        options.num_threads = self.num_threads
        options.random_seed = self.random_seed
        options.mapper.bundle_adjustment.refine_focal_length = self.refine_intrinsics
        options.mapper.bundle_adjustment.refine_extra_params = self.refine_intrinsics
        return options

    def _set_model_options(self, options) -> None:
        options.multiple_models = self.multiple_models
        if self.min_model_size is not None:
            options.min_model_size = self.min_model_size


@dataclass(frozen=True)
class ModelSummary:
    """One sparse model: its folder and the numbers printed by ``reconstruct``."""

    path: str
    registered_images: int
    points: int
    mean_track_length: float
    mean_reprojection_error: float

    @classmethod
    def of(cls, path: Path, reconstruction: pycolmap.Reconstruction) -> ModelSummary:
        return cls(
            path=str(path),
            registered_images=reconstruction.num_reg_images(),
            points=reconstruction.num_points3D(),
            mean_track_length=reconstruction.compute_mean_track_length(),
            mean_reprojection_error=reconstruction.compute_mean_reprojection_error(),
        )

    def summary(self) -> str:
        return (
            f"{self.path}: {self.registered_images} images, {self.points} points, "
            f"mean track length {self.mean_track_length:.2f}, "
            f"mean reprojection error {self.mean_reprojection_error:.3f} px"
        )


@dataclass(frozen=True)
class ReconstructReport:
    """What ``reconstruct`` did; ``skipped`` means existing models were kept and summarized."""

    output: str
    mapper: str
    images: int
    models: tuple[ModelSummary, ...]
    skipped: bool = False
    seconds: float = 0.0

    @property
    def registered_images(self) -> int:
        return sum(model.registered_images for model in self.models)

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        how = "existing models kept" if self.skipped else f"{self.mapper}, {self.seconds:.1f} s"
        lines = [
            f"{len(self.models)} model(s), {self.registered_images} of {self.images} images "
            f"registered ({how})"
        ]
        return "\n".join(lines + [f"  {model.summary()}" for model in self.models])


def reconstruct(
    database: str | Path,
    image_dir: str | Path,
    output_dir: str | Path,
    options: ReconstructOptions | None = None,
    recording: Recording | None = None,
    *,
    overwrite: bool = False,
    progress: bool = True,
) -> ReconstructReport:
    """Map a verified database into sparse models ``output_dir/0``, ``output_dir/1``, ...

    Existing models are kept and summarized unless ``overwrite``; ``progress`` goes to stderr.
    ``recording``, a ``scnet_sfm.viz.Recording``, receives each model (new or kept).

    Raises:
        DatabaseError: the database cannot be read or has no verified pairs.
        MappingError: the image folder is missing or no model could be built.
    """
    options = options or ReconstructOptions()
    database, image_dir, output_dir = Path(database), Path(image_dir), Path(output_dir)
    num_images = _check_mappable(database, image_dir)
    existing = model_dirs(output_dir)
    skipped = bool(existing) and not overwrite
    start = time.perf_counter()
    if skipped:
        reconstructions = {int(path.name): pycolmap.Reconstruction(path) for path in existing}
    else:
        remove_models(output_dir)
        output_dir.mkdir(parents=True, exist_ok=True)
        reconstructions = _map(database, image_dir, output_dir, options, num_images, progress)
    if not reconstructions:
        raise MappingError(f"no model could be built from {database}: {_no_model_hint(options)}")
    seconds = time.perf_counter() - start
    if recording is not None:
        from . import viz

        for index, reconstruction in sorted(reconstructions.items()):
            viz.log_reconstruction(recording, reconstruction, image_dir, name=str(index))
    models = tuple(
        ModelSummary.of(output_dir / str(index), reconstruction)
        for index, reconstruction in sorted(reconstructions.items())
    )
    return ReconstructReport(str(output_dir), options.mapper, num_images, models, skipped, seconds)


def model_dirs(output_dir: str | Path) -> list[Path]:
    """The sparse models in ``output_dir``: numbered folders holding a COLMAP model."""
    output_dir = Path(output_dir)
    if not output_dir.is_dir():
        return []
    found = [path for path in output_dir.iterdir() if path.name.isdigit() and _is_model(path)]
    return sorted(found, key=lambda path: int(path.name))


def remove_models(output_dir: str | Path) -> None:
    """Delete the numbered models of ``output_dir``; anything else there is kept."""
    for path in model_dirs(output_dir):
        shutil.rmtree(path)


def _is_model(path: Path) -> bool:
    return all(
        (path / f"{name}.bin").is_file() or (path / f"{name}.txt").is_file()
        for name in _MODEL_FILES
    )


def _no_model_hint(options: ReconstructOptions) -> str:
    """What a user can try when a mapper made no model."""
    if options.mapper == "global":
        # Its rotation and translation averaging can fail on a graph the incremental mapper
        # maps, and its outcome changes with the seed (docs/benchmarks.md, Sacre Coeur).
        return (
            "the global mapper failed on its view graph (try another --seed, the incremental "
            "mapper, mutual_nn matching or more overlapping images)"
        )
    return (
        "too few verified pairs connect the images (try mutual_nn matching, a lower "
        "--min-inliers, or more overlapping images)"
    )


def _check_mappable(database: Path, image_dir: Path) -> int:
    """The number of images in the database; raises unless mapping can start."""
    colmap.check_database(database, writable=False)
    if not image_dir.is_dir():
        raise MappingError(f"image folder not found: {image_dir}")
    with colmap.open_read_only(database) as reader:
        if reader.num_verified_pairs() == 0:
            raise DatabaseError(
                f"{database} has no verified pairs; run `scnet-sfm verify {database}` first"
            )
        return len(reader.images())


def _map(
    database: Path,
    image_dir: Path,
    output_dir: Path,
    options: ReconstructOptions,
    num_images: int,
    progress: bool,
) -> dict[int, pycolmap.Reconstruction]:
    if options.mapper == "global":
        # The global mapper registers all images at once: there is nothing to count.
        note(progress, f"global mapping of {num_images} images")
        with colmap_errors("global mapping"), quiet_colmap(not progress):
            return pycolmap.global_mapping(
                database, image_dir, output_dir, options.global_options()
            )
    with (
        registration_bar(num_images, progress) as bar,
        colmap_errors("incremental mapping"),
        quiet_colmap(not progress),
    ):
        on_initial_pair, on_next_image = registration_callbacks(bar)
        return pycolmap.incremental_mapping(
            database,
            image_dir,
            output_dir,
            options.incremental_options(),
            initial_image_pair_callback=on_initial_pair,
            next_image_callback=on_next_image,
        )


def registration_bar(total: int, enabled: bool):
    """The images registered in the model being built, of all the database's."""
    return progress_bar(total, enabled, "register", "image")


def registration_callbacks(bar):
    """The incremental mapper's callbacks for :func:`registration_bar`: an initial pair
    registers two images and starts a model, so the count starts again from two (counted
    over all models, the images of models the mapper tried and discarded ran past the
    total); each next image adds one."""

    def on_initial_pair() -> None:
        bar.reset()
        bar.update(2)

    return on_initial_pair, lambda: bar.update(1)

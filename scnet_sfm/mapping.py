"""Feature extraction, matching and mapping with pycolmap, and the whole ``run`` chain.

``reconstruct(database, images, output)`` maps a verified database with pycolmap's incremental
(or global) mapper and writes the sparse models as ``output/0``, ``output/1``, ...
``run(images, workspace)`` chains the stages in one workspace::

    workspace/database.db     SIFT features, raw matches, SC-Net's two-view geometries
    workspace/sparse/<n>/     the sparse models

Every stage resumes, so a re-run does only what is missing:

- extraction runs for the images that have no keypoints in the database;
- matching runs only when some pair that pycolmap's pair generator plans has no matches row
  (pycolmap then matches just those pairs);
- verification skips the pairs its journal records as done (see ``scnet_sfm.verify``);
- mapping is skipped when a model exists, unless ``overwrite`` is set or an earlier stage of
  this run changed the database (the old model would be stale).

Matching never runs pycolmap's geometric verification: SC-Net does it. Changing camera or
matching options does not redo finished stages; start a new workspace for that.
"""

from __future__ import annotations

import contextlib
import shutil
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pycolmap

from . import colmap
from .config import from_mapping, load_yaml
from .device import check_device_name
from .errors import ConfigError, DatabaseError, MappingError, WeightsError
from .model.weights import default_weights_path
from .verify import VerifyOptions, VerifyReport, verify_database

if TYPE_CHECKING:
    from .viz import Recording

DATABASE_NAME = "database.db"
SPARSE_DIR = "sparse"
# Formats every COLMAP build reads; other files in the image folder are ignored.
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".ppm", ".pgm")
MATCHERS = ("exhaustive", "sequential")
MAPPERS = ("incremental", "global")
_MODEL_FILES = ("cameras", "images", "points3D")
_MATCH_FUNCTIONS = {
    "exhaustive": pycolmap.match_exhaustive,
    "sequential": pycolmap.match_sequential,
}


# --------------------------------------------------------------------------- options


@dataclass(frozen=True)
class ExtractionOptions:
    """SIFT extraction and camera options (COLMAP's defaults unless noted).

    Attributes:
        camera_model: COLMAP camera model name, e.g. SIMPLE_RADIAL, PINHOLE, OPENCV.
        single_camera: all images share one camera (same device, same zoom).
        camera_params: known intrinsics in the model's parameter order (SIMPLE_RADIAL:
            f, cx, cy, k); empty: a focal length from EXIF or 1.2 x the image size.
        max_image_size: images are downscaled so that their longer side is at most this
            (COLMAP's command line default).
        max_num_features: SIFT features kept per image.
        device: auto (CUDA when pycolmap is built with it), cpu or cuda.
        num_threads: CPU threads; -1 uses all.
    """

    camera_model: str = "SIMPLE_RADIAL"
    single_camera: bool = False
    camera_params: tuple[float, ...] = ()
    max_image_size: int = 3200
    max_num_features: int = 8192
    device: str = "auto"
    num_threads: int = -1

    def __post_init__(self) -> None:
        object.__setattr__(self, "camera_params", _parse_params(self.camera_params))
        names = pycolmap.CameraModelId.__members__
        if self.camera_model not in names or self.camera_model == "INVALID":
            known = ", ".join(name for name in names if name != "INVALID")
            raise ConfigError(f"unknown camera model {self.camera_model!r}; known: {known}")
        expected = _num_camera_params(self.camera_model)
        if self.camera_params and len(self.camera_params) != expected:
            raise ConfigError(
                f"{self.camera_model} takes {expected} camera parameters "
                f"({_camera_params_info(self.camera_model)}), got {len(self.camera_params)}"
            )
        _check_positive(self, "max_image_size", "max_num_features")
        check_device_name(self.device)

    def camera_mode(self) -> pycolmap.CameraMode:
        return pycolmap.CameraMode.SINGLE if self.single_camera else pycolmap.CameraMode.AUTO

    def reader_options(self) -> pycolmap.ImageReaderOptions:
        options = pycolmap.ImageReaderOptions()
        options.camera_model = self.camera_model
        # COLMAP marks a camera given this way as having a prior focal length.
        options.camera_params = ",".join(repr(p) for p in self.camera_params)
        return options

    def extraction_options(self) -> pycolmap.FeatureExtractionOptions:
        options = pycolmap.FeatureExtractionOptions()
        options.max_image_size = self.max_image_size
        options.num_threads = self.num_threads
        options.sift.max_num_features = self.max_num_features
        return options


@dataclass(frozen=True)
class MatchingOptions:
    """SIFT matching options (COLMAP's defaults unless noted).

    Attributes:
        method: exhaustive (every pair) or sequential (neighbours in name order, for videos).
        mutual_nn: mutual nearest neighbours without Lowe's ratio test. COLMAP needs the ratio
            test to keep outliers down; SC-Net removes them, so the looser matching can keep more
            true matches (repetitive or weakly textured scenes lose many to the ratio test).
        max_ratio: Lowe's ratio test threshold (ignored with ``mutual_nn``).
        max_num_matches: matches kept per pair.
        overlap: sequential: each image is matched with this many following images.
        quadratic_overlap: sequential: also match the images 2, 4, 8, ... ahead.
        device: auto (CUDA when pycolmap is built with it), cpu or cuda.
        num_threads: CPU threads; -1 uses all.
    """

    method: str = "exhaustive"
    mutual_nn: bool = False
    max_ratio: float = 0.8
    max_num_matches: int = 32768
    overlap: int = 10
    quadratic_overlap: bool = True
    device: str = "auto"
    num_threads: int = -1

    def __post_init__(self) -> None:
        if self.method not in MATCHERS:
            raise ConfigError(f"matching method must be one of {MATCHERS}, got {self.method!r}")
        if not 0 < self.max_ratio <= 1:
            raise ConfigError(f"max_ratio must be in (0, 1], got {self.max_ratio}")
        _check_positive(self, "max_num_matches", "overlap")
        check_device_name(self.device)

    def matching_options(self) -> pycolmap.FeatureMatchingOptions:
        options = pycolmap.FeatureMatchingOptions()
        options.num_threads = self.num_threads
        options.max_num_matches = self.max_num_matches
        options.skip_geometric_verification = True  # SC-Net verifies
        options.sift.cross_check = True  # mutual nearest neighbours (COLMAP's default too)
        options.sift.max_ratio = 1.0 if self.mutual_nn else self.max_ratio
        return options

    def pairing_options(self) -> colmap.PairingOptions:
        if self.method == "exhaustive":
            return pycolmap.ExhaustivePairingOptions()
        options = pycolmap.SequentialPairingOptions()
        options.overlap = self.overlap
        options.quadratic_overlap = self.quadratic_overlap
        return options


@dataclass(frozen=True)
class ReconstructOptions:
    """Mapping options (pycolmap's defaults unless noted).

    Attributes:
        mapper: incremental (COLMAP's mapper) or global (pycolmap's global mapper, GLOMAP).
        multiple_models: keep mapping the images left over into further models.
        refine_intrinsics: refine focal length and distortion in bundle adjustment; turn off
            for known intrinsics (``ExtractionOptions.camera_params``).
        num_threads: CPU threads; -1 uses all.
        random_seed: fixed so that a re-run maps the same model (-1 seeds from the clock).
        overwrite: map again although a model exists (replaces the numbered model folders).
        progress: show progress on stderr.
    """

    mapper: str = "incremental"
    multiple_models: bool = True
    refine_intrinsics: bool = True
    num_threads: int = -1
    random_seed: int = 0
    overwrite: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if self.mapper not in MAPPERS:
            raise ConfigError(f"mapper must be one of {MAPPERS}, got {self.mapper!r}")

    def incremental_options(self) -> pycolmap.IncrementalPipelineOptions:
        options = pycolmap.IncrementalPipelineOptions()
        options.multiple_models = self.multiple_models
        options.num_threads = self.num_threads
        options.random_seed = self.random_seed
        options.ba_refine_focal_length = self.refine_intrinsics
        options.ba_refine_extra_params = self.refine_intrinsics
        options.mapper.abs_pose_refine_focal_length = self.refine_intrinsics
        options.mapper.abs_pose_refine_extra_params = self.refine_intrinsics
        return options

    def global_options(self) -> pycolmap.GlobalPipelineOptions:
        options = pycolmap.GlobalPipelineOptions()
        options.multiple_models = self.multiple_models
        options.num_threads = self.num_threads
        options.random_seed = self.random_seed
        options.mapper.bundle_adjustment.refine_focal_length = self.refine_intrinsics
        options.mapper.bundle_adjustment.refine_extra_params = self.refine_intrinsics
        return options


@dataclass(frozen=True)
class RunOptions:
    """Options of :func:`run`, one section per stage (``configs/run/*.yaml`` presets).

    Attributes:
        extraction: SIFT extraction and cameras.
        matching: SIFT matching.
        verify: SC-Net verification; ``weights`` None uses the shipped weights. ``backup``,
            ``output`` and ``dry_run`` do not apply: run verifies its own workspace database
            in place (raw matches are never touched, so nothing needs a backup).
        reconstruct: mapping.
        progress: progress of every stage on stderr (overrides ``verify.progress`` and
            ``reconstruct.progress``).
    """

    extraction: ExtractionOptions = field(default_factory=ExtractionOptions)
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    verify: VerifyOptions = field(default_factory=VerifyOptions)
    reconstruct: ReconstructOptions = field(default_factory=ReconstructOptions)
    progress: bool = True

    def __post_init__(self) -> None:
        if self.verify.output is not None or self.verify.dry_run:
            raise ConfigError("verify.output and verify.dry_run do not apply inside run")


def load_run_options(
    config: str | Path | None = None, overrides: Mapping[str, Any] | None = None
) -> RunOptions:
    """RunOptions from a YAML preset (or the defaults) with ``section.key`` overrides on top.

    Overrides whose value is None are left out, so that unset command line flags keep the
    preset's values.
    """
    values = load_yaml(config) if config is not None else {}
    for key, value in (overrides or {}).items():
        if value is not None:
            _set_dotted(values, key, value)
    return from_mapping(RunOptions, values)


def _set_dotted(values: dict[str, Any], key: str, value: Any) -> None:
    *parents, leaf = key.split(".")
    node = values
    for parent in parents:
        node = node.setdefault(parent, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{key}: {parent} must be a mapping in the config")
    node[leaf] = value


# --------------------------------------------------------------------------- reports


@dataclass(frozen=True)
class ExtractionReport:
    """What extraction did: ``extracted`` images now, ``skipped`` ones had keypoints already;
    ``unreadable`` are images pycolmap could not read (they are tried again next time)."""

    images: int
    extracted: int
    unreadable: tuple[str, ...] = ()

    @property
    def skipped(self) -> int:
        return self.images - self.extracted

    def summary(self) -> str:
        text = f"extraction: {self.extracted} images extracted, {self.skipped} already done"
        if self.unreadable:
            shown = ", ".join(self.unreadable[:3])
            text += f"; {len(self.unreadable)} unreadable ({shown})"
        return text


@dataclass(frozen=True)
class MatchingReport:
    """What matching did: ``pairs`` planned by the pair generator, ``matched`` of them now."""

    method: str
    pairs: int
    matched: int

    def summary(self) -> str:
        done = self.pairs - self.matched
        return f"matching ({self.method}): {self.matched} pairs matched, {done} already done"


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


@dataclass(frozen=True)
class RunReport:
    """The reports of the four stages of :func:`run`."""

    workspace: str
    extraction: ExtractionReport
    matching: MatchingReport
    verify: VerifyReport
    reconstruct: ReconstructReport

    def to_dict(self) -> dict:
        return {
            "workspace": self.workspace,
            "extraction": asdict(self.extraction),
            "matching": asdict(self.matching),
            "verify": self.verify.to_dict(),
            "reconstruct": self.reconstruct.to_dict(),
        }

    def summary(self) -> str:
        stages = (self.extraction, self.matching)
        return "\n".join(
            [stage.summary() for stage in stages]
            + [f"verify: {self.verify.summary()}", f"reconstruct: {self.reconstruct.summary()}"]
        )


# --------------------------------------------------------------------------- stages


def list_images(image_dir: str | Path) -> list[str]:
    """Image names under ``image_dir`` as COLMAP stores them: relative POSIX paths, sorted."""
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise MappingError(f"image folder not found: {image_dir}")
    names = sorted(
        path.relative_to(image_dir).as_posix()
        for path in image_dir.rglob("*")
        if path.is_file() and path.suffix.lower() in IMAGE_EXTENSIONS
    )
    if not names:
        raise MappingError(f"no images in {image_dir} (looked for {', '.join(IMAGE_EXTENSIONS)})")
    return names


def extract_features(
    database: str | Path,
    image_dir: str | Path,
    options: ExtractionOptions | None = None,
    *,
    progress: bool = True,
) -> ExtractionReport:
    """Extract SIFT features of the images in ``image_dir`` that have none in the database.

    Creates the database if needed. Images already extracted are left alone, with the camera
    they got then; with ``single_camera`` new images join that camera.
    """
    options = options or ExtractionOptions()
    database = Path(database)
    names = list_images(image_dir)
    cameras_before = _extracted_images(database)
    todo = [name for name in names if name not in cameras_before]
    if todo:
        reader_options = options.reader_options()
        shared = set(cameras_before.values())
        if options.single_camera and len(shared) == 1:
            # pycolmap's single camera mode makes a new camera per call: join the first one.
            reader_options.existing_camera_id = shared.pop()
        _note(progress, f"extracting SIFT features of {len(todo)} images")
        with _colmap_errors("feature extraction"), _quiet_colmap():
            pycolmap.extract_features(
                database,
                image_dir,
                image_names=todo,
                camera_mode=options.camera_mode(),
                reader_options=reader_options,
                extraction_options=options.extraction_options(),
                device=_device(options.device),
            )
    extracted = _extracted_images(database)
    unreadable = tuple(name for name in todo if name not in extracted)
    return ExtractionReport(len(names), len(todo) - len(unreadable), unreadable)


def match_features(
    database: str | Path, options: MatchingOptions | None = None, *, progress: bool = True
) -> MatchingReport:
    """Match the pairs the chosen pairing plans that have no matches yet, without verification."""
    options = options or MatchingOptions()
    database = Path(database)
    pairing = options.pairing_options()
    with _quiet_colmap():
        planned = colmap.planned_pair_ids(database, pairing)
    with colmap.open_read_only(database) as reader:
        missing = planned - reader.attempted_pair_ids()
    if missing:
        _note(progress, f"matching {len(missing)} image pairs ({options.method})")
        match = _MATCH_FUNCTIONS[options.method]
        with _colmap_errors("feature matching"), _quiet_colmap():
            match(
                database,
                matching_options=options.matching_options(),
                pairing_options=pairing,
                device=_device(options.device),
            )
    return MatchingReport(options.method, len(planned), len(missing))


def reconstruct(
    database: str | Path,
    image_dir: str | Path,
    output_dir: str | Path,
    options: ReconstructOptions | None = None,
    recording: Recording | None = None,
) -> ReconstructReport:
    """Map a verified database into sparse models ``output_dir/0``, ``output_dir/1``, ...

    Existing models are kept and summarized unless ``options.overwrite``. ``recording``, a
    ``scnet_sfm.viz.Recording``, receives each model (new or kept).

    Raises:
        DatabaseError: the database cannot be read or has no verified pairs.
        MappingError: the image folder is missing or no model could be built.
    """
    options = options or ReconstructOptions()
    database, image_dir, output_dir = Path(database), Path(image_dir), Path(output_dir)
    num_images = _check_mappable(database, image_dir)
    existing = model_dirs(output_dir)
    skipped = bool(existing) and not options.overwrite
    start = time.perf_counter()
    if skipped:
        reconstructions = {int(path.name): pycolmap.Reconstruction(path) for path in existing}
    else:
        for path in existing:
            shutil.rmtree(path)
        output_dir.mkdir(parents=True, exist_ok=True)
        reconstructions = _map(database, image_dir, output_dir, options, num_images)
    if not reconstructions:
        raise MappingError(
            f"no model could be built from {database}: too few verified pairs connect the "
            "images (try mutual_nn matching, a lower --min-inliers, or more overlapping images)"
        )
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


def _is_model(path: Path) -> bool:
    return all(
        (path / f"{name}.bin").is_file() or (path / f"{name}.txt").is_file()
        for name in _MODEL_FILES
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
) -> dict[int, pycolmap.Reconstruction]:
    if options.mapper == "global":
        # The global mapper registers all images at once: there is nothing to count.
        _note(options.progress, f"global mapping of {num_images} images")
        with _colmap_errors("global mapping"), _quiet_colmap():
            return pycolmap.global_mapping(
                database, image_dir, output_dir, options.global_options()
            )
    with (
        _registration_bar(num_images, options.progress) as bar,
        _colmap_errors("incremental mapping"),
        _quiet_colmap(),
    ):
        return pycolmap.incremental_mapping(
            database,
            image_dir,
            output_dir,
            options.incremental_options(),
            initial_image_pair_callback=lambda: bar.update(2),
            next_image_callback=lambda: bar.update(1),
        )


def run(
    image_dir: str | Path,
    workspace: str | Path,
    options: RunOptions | None = None,
    recording: Recording | None = None,
    rerun_pairs: int = 100,
) -> RunReport:
    """Extract, match, verify with SC-Net and map the images of ``image_dir`` in ``workspace``.

    See the module docstring for the workspace layout and how stages resume. ``recording``, a
    ``scnet_sfm.viz.Recording``, receives a sample of at most ``rerun_pairs`` of the pairs
    verified now, and the models.
    """
    from .viz import pair_logger

    options = options or RunOptions()
    image_dir, workspace = Path(image_dir), Path(workspace)
    if options.verify.weights is None and default_weights_path() is None:
        # Found out before the slow stages rather than after them.
        raise WeightsError("this scnet-sfm build ships no default weights; pass --weights FILE")
    list_images(image_dir)  # a missing or empty folder fails before the workspace is made
    workspace.mkdir(parents=True, exist_ok=True)
    database = workspace / DATABASE_NAME
    progress = options.progress
    extraction = extract_features(database, image_dir, options.extraction, progress=progress)
    matching = match_features(database, options.matching, progress=progress)
    verify_options = replace(options.verify, backup=False, progress=progress)
    with pair_logger(recording, database, image_dir, max_pairs=rerun_pairs) as on_pair:
        verification = verify_database(database, verify_options, on_pair=on_pair)
    verified_now = verification.pairs_verified + verification.pairs_rejected
    changed = bool(extraction.extracted or matching.matched or verified_now)
    reconstruct_options = replace(
        options.reconstruct,
        overwrite=options.reconstruct.overwrite or changed,
        progress=progress,
    )
    reconstruction = reconstruct(
        database, image_dir, workspace / SPARSE_DIR, reconstruct_options, recording
    )
    return RunReport(str(workspace), extraction, matching, verification, reconstruction)


# --------------------------------------------------------------------------- helpers


def _extracted_images(database: Path) -> dict[str, int]:
    """Camera id by image name, for the images that have keypoints."""
    if not database.exists():
        return {}
    with colmap.open_read_only(database) as reader:
        extracted = reader.num_keypoints()
        return {
            name: camera_id
            for image_id, (name, camera_id) in reader.images().items()
            if image_id in extracted
        }


def _parse_params(params: str | tuple | list) -> tuple[float, ...]:
    """Camera parameters from a sequence or a comma-separated string ("1500,320,240,0")."""
    items = params.split(",") if isinstance(params, str) else params
    try:
        return tuple(float(item) for item in items if str(item).strip())
    except ValueError:
        raise ConfigError(f"camera_params must be numbers, got {params!r}") from None


def _num_camera_params(model: str) -> int:
    return len(_probe_camera(model).params)


def _camera_params_info(model: str) -> str:
    return _probe_camera(model).params_info


def _probe_camera(model: str) -> pycolmap.Camera:
    return pycolmap.Camera.create_from_model_name(0, model, 1.0, 1, 1)


def _check_positive(options: object, *names: str) -> None:
    for name in names:
        if getattr(options, name) < 1:
            raise ConfigError(f"{name} must be at least 1, got {getattr(options, name)}")


def _device(name: str) -> pycolmap.Device:
    # pycolmap only fails a check without saying why when asked for CUDA it was built without.
    if name == "cuda" and not pycolmap.has_cuda:
        raise MappingError(
            "device cuda: this pycolmap is built without CUDA; use device auto (CUDA where each "
            "stage's library has it) or cpu, or install a CUDA build of pycolmap"
        )
    return getattr(pycolmap.Device, name)


def _note(enabled: bool, message: str) -> None:
    """A progress line on stderr (stdout carries the summary and --json)."""
    if enabled:
        from tqdm import tqdm

        tqdm.write(message, file=sys.stderr)


def _registration_bar(total: int, enabled: bool):
    """Counts registrations (an initial pair registers two images); with several models
    the count covers them all."""
    from tqdm import tqdm

    return tqdm(total=total, unit="image", desc="register", disable=not enabled, leave=False)


@contextlib.contextmanager
def _colmap_errors(stage: str) -> Iterator[None]:
    # pycolmap reports bad input (an unreadable database, a failed check) as RuntimeError.
    try:
        yield
    except RuntimeError as error:
        raise MappingError(f"{stage} failed: {error}") from error


@contextlib.contextmanager
def _quiet_colmap() -> Iterator[None]:
    """Hide COLMAP's INFO log while the stages run: the reports and progress bars say it."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = pycolmap.logging.Level.WARNING.value
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous

"""Stage 1: SIFT features of an image folder into a COLMAP database (pycolmap).

``extract_features(database, images)`` extracts the images that have no keypoints yet, so a
re-run does only what is missing.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pycolmap

from . import colmap
from .device import check_device_name
from .errors import ConfigError, MappingError
from .stages import (
    check_positive,
    chunks,
    colmap_errors,
    progress_bar,
    pycolmap_device,
    quiet_colmap,
)

# Formats every COLMAP build reads; other files in the image folder are ignored.
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".ppm", ".pgm")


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
        check_positive(self, "max_image_size", "max_num_features")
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
    extracted = _extracted_images(database)
    todo = [name for name in names if name not in extracted]
    with progress_bar(len(todo), progress, "extract", "image") as bar:
        for chunk in chunks(todo):
            _extract(database, Path(image_dir), chunk, options, extracted, quiet=not progress)
            bar.update(len(chunk))
            extracted = _extracted_images(database)
    unreadable = tuple(name for name in todo if name not in extracted)
    return ExtractionReport(len(names), len(todo) - len(unreadable), unreadable)


def _extract(
    database: Path,
    image_dir: Path,
    names: list[str],
    options: ExtractionOptions,
    extracted: dict[str, int],
    *,
    quiet: bool,
) -> None:
    """One pycolmap call on ``names``; ``extracted``: camera by image name, before it."""
    reader_options = options.reader_options()
    shared = set(extracted.values())
    if options.single_camera and len(shared) == 1:
        # pycolmap's single camera mode makes a new camera per call: join the first one.
        reader_options.existing_camera_id = shared.pop()
    with colmap_errors("feature extraction"), quiet_colmap(quiet):
        pycolmap.extract_features(
            database,
            image_dir,
            image_names=names,
            camera_mode=options.camera_mode(),
            reader_options=reader_options,
            extraction_options=options.extraction_options(),
            device=pycolmap_device(options.device),
        )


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

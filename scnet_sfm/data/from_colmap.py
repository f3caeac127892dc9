"""Labelled training pairs from a COLMAP reconstruction and its database.

The sparse model's poses are the pseudo ground truth, as YFCC100M and SUN3D were labelled for
OANet: for every matched pair of images that are both registered in the model,

- ``corr`` is exactly what ``scnet-sfm verify`` feeds SC-Net (``PairReader.read``: keypoints
  normalized through the DATABASE cameras, matches that cannot be undistorted at the origin),
  so a network trained on these files sees the inputs it will verify;
- R, t (unit t) is the model's relative pose cam2_from_cam1 and E = [t]x R (unit norm);
- ``distances`` is the squared symmetric epipolar distance under E of the same keypoints
  normalized through the MODEL's (refined) cameras: a pose is only correct together with the
  intrinsics it was refined with, and the database cameras (often COLMAP's focal guess) would
  blur the labels. Matches that cannot be undistorted get ``PAD_DISTANCE`` (an outlier).

Images of the model are found by name, so a model mapped from another copy of the database
(other image ids) still works. The database is opened like ``verify`` opens it
(``ColmapDatabase``: pycolmap writes its header and migrates an old schema in place).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from .. import colmap
from ..colmap import ColmapDatabase, ImagePair, cam2_from_cam1
from ..data.dataset import PAD_DISTANCE, PairRecord, write_pairs
from ..epipolar import essential_from_pose, symmetric_epipolar_distance
from ..errors import DataError
from ..inputs import MIN_CORRESPONDENCES, PairReader

# A relative translation shorter than this (in model units) has no direction to label with.
MIN_BASELINE = 1e-9
# The paper's (OANet's) inlier cut on the squared symmetric epipolar distance, for the report.
INLIER_THRESHOLD = 1e-4
SKIP_UNREGISTERED = "unregistered"  # an image of the pair is not (posed) in the model
SKIP_FEW_MATCHES = "few_matches"  # fewer raw matches than min_matches
SKIP_NO_BASELINE = "no_baseline"  # both images were taken from the same centre


@dataclass(frozen=True)
class ExportOptions:
    """Options of :func:`export_colmap_pairs`.

    Attributes:
        min_matches: pairs with fewer raw matches are skipped (default 8, the 8-point minimum
            that verify also applies).
        max_pairs: stop after writing this many pairs, in ascending pair id order (None: all).
        source: the pairs' ``source`` attr; None uses the database's folder name (the scene).
        overwrite: replace an existing output file.
    """

    min_matches: int = MIN_CORRESPONDENCES
    max_pairs: int | None = None
    source: str | None = None
    overwrite: bool = False

    def __post_init__(self) -> None:
        if self.min_matches < 1:
            raise DataError(f"min_matches must be at least 1, got {self.min_matches}")
        if self.max_pairs is not None and self.max_pairs < 1:
            raise DataError(f"max_pairs must be at least 1 (or None for all), got {self.max_pairs}")


@dataclass
class ExportReport:
    """What an export did: pairs written, pairs skipped by reason, inliers among the matches."""

    output: str
    pairs_total: int = 0
    pairs_written: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    matches: int = 0
    inliers: int = 0
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        skipped = ", ".join(f"{count} {reason}" for reason, count in sorted(self.skipped.items()))
        ratio = self.inliers / self.matches if self.matches else 0.0
        return (
            f"{self.pairs_written} of {self.pairs_total} pairs written to {self.output} "
            f"(skipped: {skipped or 'none'}); {self.inliers} inliers of {self.matches} matches "
            f"({ratio:.1%}); {self.seconds:.1f} s"
        )


class ModelCameraReader(PairReader):
    """PairReader that normalizes through the model's cameras (for labels, not for inputs)."""

    def __init__(self, db: ColmapDatabase, cameras: dict[int, pycolmap.Camera]):
        super().__init__(db)
        self.cameras = cameras  # database image id -> the model's camera of that image

    def camera(self, image_id: int) -> pycolmap.Camera:
        return self.cameras[image_id]


def registered_images(
    db: ColmapDatabase, model: pycolmap.Reconstruction
) -> dict[int, pycolmap.Image]:
    """Database image id -> the model's posed image of the same name."""
    by_name = {image.name: image for image in model.images.values() if image.has_pose}
    return {
        image_id: by_name[image.name]
        for image_id, image in db.images().items()
        if image.name in by_name
    }


def label_pair(
    inputs: PairReader, labels: ModelCameraReader, images: dict, pair: ImagePair, source: str
) -> PairRecord | str:
    """The labelled record of one pair, or the reason it is skipped."""
    image1, image2 = images[pair.image_id1], images[pair.image_id2]
    rotation, translation = cam2_from_cam1(image1.cam_from_world(), image2.cam_from_world())
    baseline = np.linalg.norm(translation)
    if baseline < MIN_BASELINE:
        return SKIP_NO_BASELINE
    translation = translation / baseline
    essential = essential_from_pose(rotation, translation)
    normalized = labels.read(pair)
    corr = normalized.corr.astype(np.float64)
    distances = symmetric_epipolar_distance(essential, corr[:, :2], corr[:, 2:])
    distances[~normalized.valid] = PAD_DISTANCE
    return PairRecord(
        inputs.read(pair).corr,
        distances.astype(np.float32),
        essential,
        rotation,
        translation,
        source=source,
        image1=image1.name,
        image2=image2.name,
        attrs={"pair_id": pair.pair_id},
    )


def labelled_records(
    db: ColmapDatabase,
    model: pycolmap.Reconstruction,
    options: ExportOptions,
    source: str,
    report: ExportReport,
) -> Iterator[PairRecord]:
    """Records of the database's matched pairs, counting skips and totals into ``report``."""
    images = registered_images(db, model)
    cameras = {image_id: model.cameras[image.camera_id] for image_id, image in images.items()}
    inputs, labels = PairReader(db), ModelCameraReader(db, cameras)
    pair_ids = db.pair_ids()
    report.pairs_total = len(pair_ids)
    for pair in db.iter_pairs(pair_ids):
        if options.max_pairs is not None and report.pairs_written >= options.max_pairs:
            return
        result = _record_or_reason(inputs, labels, images, pair, source, options)
        if isinstance(result, str):
            report.skipped[result] = report.skipped.get(result, 0) + 1
            continue
        report.pairs_written += 1
        report.matches += len(result.corr)
        report.inliers += int((result.distances < INLIER_THRESHOLD).sum())
        yield result


def _record_or_reason(inputs, labels, images, pair, source, options) -> PairRecord | str:
    if pair.image_id1 not in images or pair.image_id2 not in images:
        return SKIP_UNREGISTERED
    if len(pair.matches) < options.min_matches:
        return SKIP_FEW_MATCHES
    return label_pair(inputs, labels, images, pair, source)


def export_colmap_pairs(
    database: str | Path,
    model_dir: str | Path,
    output: str | Path,
    options: ExportOptions | None = None,
) -> ExportReport:
    """Write the database's matched, registered pairs, labelled by the model, to ``output``
    (the scnet_sfm.data.dataset layout). See the module docstring for the conventions."""
    options = options or ExportOptions()
    database, output = Path(database), Path(output)
    start = time.perf_counter()
    if output.exists() and not options.overwrite:
        raise DataError(f"{output} exists; pass --overwrite to replace it")
    colmap.check_database(database)
    colmap.check_keypoints(database)
    model = colmap.read_model(model_dir)
    source = options.source or database.resolve().parent.name
    report = ExportReport(output=str(output))
    generator = json.dumps(
        {"database": str(database), "model": str(model_dir), "options": asdict(options)}
    )
    with ColmapDatabase(database) as db:
        write_pairs(
            output,
            labelled_records(db, model, options, source, report),
            attrs={"generator": generator},
            overwrite=options.overwrite,
        )
    report.seconds = time.perf_counter() - start
    return report

"""Ground truth: the true cameras and poses of the images, and the GT labels of raw matches.

``load_ground_truth`` reads a COLMAP sparse model folder (binary or text) or a ``gt.json``
mapping image names to ``{"K", "R", "t", "width", "height"}`` with R, t world-to-camera
(x_cam = R x_world + t). K is used as given, in COLMAP's keypoint convention.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from .. import colmap
from ..colmap import DatabaseReader, cam2_from_cam1
from ..epipolar import sampson_error, skew
from ..errors import EvaluationError
from .options import EvaluateOptions


@dataclass(frozen=True)
class GroundTruthView:
    """One image's ground truth.

    Attributes:
        camera: intrinsics (any COLMAP camera model; gt.json gives PINHOLE).
        cam_from_world: world-to-camera pose.
        point3D_ids: ids of the 3D points the image observes; None without points.
    """

    camera: pycolmap.Camera
    cam_from_world: pycolmap.Rigid3d
    point3D_ids: frozenset[int] | None = None


@dataclass(frozen=True)
class GroundTruth:
    """Ground-truth views by image name, and the files they were read from."""

    views: Mapping[str, GroundTruthView]
    files: tuple[Path, ...]

    def relative_pose(self, name1: str, name2: str) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) of cam2_from_cam1 of two images, x2 = R x1 + t."""
        return cam2_from_cam1(self.views[name1].cam_from_world, self.views[name2].cam_from_world)

    def shared_points(self, name1: str, name2: str) -> int | None:
        """3D points both images observe; None when the ground truth has no points."""
        points1, points2 = self.views[name1].point3D_ids, self.views[name2].point3D_ids
        return None if points1 is None or points2 is None else len(points1 & points2)


def load_ground_truth(path: str | Path) -> GroundTruth:
    """Read a COLMAP sparse model folder or a gt.json file (see the module docstring)."""
    path = Path(path)
    if path.is_dir():
        return _load_model_ground_truth(path)
    if path.is_file():
        return _load_json_ground_truth(path)
    raise EvaluationError(f"ground truth not found: {path} (a sparse model folder or gt.json)")


def _load_model_ground_truth(path: Path) -> GroundTruth:
    files = tuple(sorted(p for p in path.iterdir() if p.suffix in (".bin", ".txt")))
    if not {"cameras", "images"} <= {p.stem for p in files}:
        raise EvaluationError(
            f"{path} is not a COLMAP sparse model (needs cameras and images .bin or .txt)"
        )
    reconstruction = colmap.read_model(path)
    has_points = reconstruction.num_points3D() > 0
    views = {
        image.name: GroundTruthView(
            camera=reconstruction.cameras[image.camera_id],
            cam_from_world=image.cam_from_world(),
            point3D_ids=_observed_points(image) if has_points else None,
        )
        for image in reconstruction.images.values()
        if image.has_pose
    }
    if not views:
        raise EvaluationError(f"the COLMAP model {path} has no registered image")
    return GroundTruth(views, files)


def _observed_points(image: pycolmap.Image) -> frozenset[int]:
    return frozenset(p.point3D_id for p in image.points2D if p.has_point3D())


def _load_json_ground_truth(path: Path) -> GroundTruth:
    try:
        entries = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise EvaluationError(f"cannot read {path} as gt.json: {error}") from error
    if not isinstance(entries, dict) or not entries:
        raise EvaluationError(f"{path} must map image names to {{K, R, t, width, height}}")
    views = {name: _json_view(path, name, entry) for name, entry in entries.items()}
    return GroundTruth(views, (path,))


def _json_view(path: Path, name: str, entry: object) -> GroundTruthView:
    expected = f"{path}: entry {name!r} needs K (3x3), R (3x3), t (3), width, height"
    try:
        K = np.asarray(entry["K"], dtype=np.float64)
        R = np.asarray(entry["R"], dtype=np.float64)
        t = np.asarray(entry["t"], dtype=np.float64).reshape(3, 1)
        width, height = int(entry["width"]), int(entry["height"])
    except (KeyError, TypeError, ValueError) as error:
        raise EvaluationError(f"{expected} ({error})") from error
    if K.shape != (3, 3) or R.shape != (3, 3):
        raise EvaluationError(f"{expected} (K is {K.shape}, R is {R.shape})")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise EvaluationError(f"{path}: R of {name!r} is not a rotation matrix")
    camera = pycolmap.Camera(
        model="PINHOLE",
        width=width,
        height=height,
        params=np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]),
        has_prior_focal_length=True,
    )
    return GroundTruthView(camera, pycolmap.Rigid3d(np.hstack([R, t])))


# --------------------------------------------------------------------------- labels


@dataclass(frozen=True)
class PairTruth:
    """Ground truth of one raw pair.

    Attributes:
        image1, image2: image names in the stored order of the raw database.
        matches: (M, 2) raw matches, stored order.
        labels: (M,) bool, the GT inlier label of each raw match.
        overlap: whether the pair has ground-truth overlap.
    """

    image1: str
    image2: str
    matches: np.ndarray
    labels: np.ndarray
    overlap: bool


class _Labeler:
    """GT labels of matches between two images; normalized keypoints cached per image."""

    def __init__(self, reader: DatabaseReader, gt: GroundTruth, options: EvaluateOptions):
        self.reader = reader
        self.gt = gt
        self.options = options
        self._normalized: dict[str, np.ndarray] = {}
        self._names = {image_id: name for image_id, (name, _) in reader.images().items()}
        self._check_cameras()

    def _check_cameras(self) -> None:
        cameras = self.reader.cameras()
        for name, camera_id in self.reader.images().values():
            view = self.gt.views.get(name)
            camera = cameras[camera_id]
            if view and (view.camera.width, view.camera.height) != (camera.width, camera.height):
                raise EvaluationError(
                    f"image {name!r} is {camera.width}x{camera.height} in {self.reader.path} but "
                    f"{view.camera.width}x{view.camera.height} in the ground truth; extract "
                    "features from the images the ground truth describes"
                )

    def name(self, image_id: int) -> str:
        return self._names[image_id]

    def has_truth(self, image_id1: int, image_id2: int) -> bool:
        return self.name(image_id1) in self.gt.views and self.name(image_id2) in self.gt.views

    def normalized(self, image_id: int) -> np.ndarray:
        name = self.name(image_id)
        if name not in self._normalized:
            keypoints = self.reader.keypoints(image_id)
            camera = self.gt.views[name].camera
            self._normalized[name] = np.asarray(camera.cam_from_img(keypoints)).reshape(-1, 2)
        return self._normalized[name]

    def labels(self, image_id1: int, image_id2: int, matches: np.ndarray) -> np.ndarray:
        """(M,) bool: which matches agree with the true epipolar geometry."""
        name1, name2 = self.name(image_id1), self.name(image_id2)
        rotation, translation = self.gt.relative_pose(name1, name2)
        essential = skew(translation) @ rotation
        x1 = self.normalized(image_id1)[matches[:, 0]]
        x2 = self.normalized(image_id2)[matches[:, 1]]
        with np.errstate(divide="ignore", invalid="ignore"):
            error = sampson_error(essential, x1, x2)
        threshold = np.mean(
            [
                self.gt.views[name].camera.cam_from_img_threshold(self.options.label_threshold_px)
                for name in (name1, name2)
            ]
        )
        return np.nan_to_num(error, nan=np.inf) < threshold**2

    def truth(self, pair_id: int, matches: np.ndarray) -> PairTruth:
        image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
        labels = self.labels(image_id1, image_id2, matches)
        name1, name2 = self.name(image_id1), self.name(image_id2)
        shared = self.gt.shared_points(name1, name2)
        support = int(labels.sum()) if shared is None else shared
        return PairTruth(name1, name2, matches, labels, support >= self.options.min_overlap)

    def truths(self) -> dict[int, PairTruth]:
        """Ground truth of every raw pair whose two images the ground truth knows."""
        matches = self.reader.matches()
        truths = {
            pair_id: self.truth(pair_id, pair_matches)
            for pair_id, pair_matches in matches.items()
            if self.has_truth(*pycolmap.pair_id_to_image_pair(pair_id))
        }
        if matches and not truths:
            raise EvaluationError(
                f"no matched pair of {self.reader.path} has both images in the ground truth; "
                "do the image names match (e.g. a folder prefix)?"
            )
        return truths


def label_pairs(
    reader: DatabaseReader, gt: GroundTruth, options: EvaluateOptions
) -> dict[int, PairTruth]:
    """Ground truth of every raw pair whose two images the ground truth knows, by pair id."""
    return _Labeler(reader, gt, options).truths()

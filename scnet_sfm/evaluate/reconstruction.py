"""A reconstruction against ground truth, after a similarity alignment of camera centres."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pycolmap

from .ground_truth import GroundTruth


@dataclass(frozen=True)
class ReconstructionScores:
    """A reconstruction against ground truth, after a similarity alignment of camera centres.

    Attributes:
        registered_images: registered images of the reconstruction.
        gt_images: images with ground truth.
        aligned_images: registered images with ground truth (those the errors are over).
        centre_error_median, centre_error_max: camera centre errors in ground-truth units;
            inf when fewer than 3 images can be aligned.
        rotation_error_median, rotation_error_max: camera rotation errors in degrees.
        mean_track_length: observations per 3D point.
        mean_reprojection_error: pixels.
        num_points3D: 3D points.
    """

    registered_images: int
    gt_images: int
    aligned_images: int
    centre_error_median: float
    centre_error_max: float
    rotation_error_median: float
    rotation_error_max: float
    mean_track_length: float
    mean_reprojection_error: float
    num_points3D: int


def align_to_ground_truth(
    reconstruction: pycolmap.Reconstruction, gt: GroundTruth
) -> tuple[pycolmap.Sim3d | None, list[str]]:
    """gt_from_reconstruction: least-squares Sim(3) (pycolmap.estimate_sim3d, Umeyama) of the
    registered camera centres onto the true ones; None when fewer than 3 images are common.
    Returns the transform and the names of the images it was estimated from.

    pycolmap gives up (None) when the true centres lie exactly in one plane, as a rendered
    ring or arc of cameras does; three non-collinear centres still determine the similarity,
    so :func:`umeyama` computes the same least-squares fit then."""
    images = {
        image.name: image
        for image in reconstruction.images.values()
        if image.has_pose and image.name in gt.views
    }
    names = sorted(images)
    if len(names) < 3:
        return None, names
    source = np.array([images[n].projection_center() for n in names])
    target = np.array([gt.views[n].cam_from_world.tgt_origin_in_src() for n in names])
    return pycolmap.estimate_sim3d(source, target) or umeyama(source, target), names


def umeyama(source: np.ndarray, target: np.ndarray) -> pycolmap.Sim3d:
    """The least-squares similarity with ``target ~ scale * R @ source + t`` (Umeyama 1991) of
    (N, 3) point sets."""
    mean_source, mean_target = source.mean(axis=0), target.mean(axis=0)
    centred_source, centred_target = source - mean_source, target - mean_target
    u, d, vt = np.linalg.svd(centred_target.T @ centred_source / len(source))
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0])
    rotation = u @ sign @ vt
    variance = (centred_source**2).sum(axis=1).mean()
    scale = float(np.trace(np.diag(d) @ sign) / variance) if variance > 0 else 1.0
    translation = mean_target - scale * rotation @ mean_source
    return pycolmap.Sim3d(scale, pycolmap.Rotation3d(rotation), translation)


def evaluate_reconstruction(
    reconstruction: pycolmap.Reconstruction, gt: GroundTruth
) -> ReconstructionScores:
    """Registered images, centre / rotation errors after alignment, track length, reprojection."""
    gt_from_rec, names = align_to_ground_truth(reconstruction, gt)
    centre_errors, rotation_errors = [math.inf], [math.inf]
    if gt_from_rec is not None:
        by_name = {image.name: image for image in reconstruction.images.values()}
        aligned = [gt_from_rec.transform_camera_world(by_name[n].cam_from_world()) for n in names]
        truth = [gt.views[n].cam_from_world for n in names]
        centre_errors = [
            float(np.linalg.norm(a.tgt_origin_in_src() - t.tgt_origin_in_src()))
            for a, t in zip(aligned, truth, strict=True)
        ]
        rotation_errors = [
            math.degrees(a.rotation.angle_to(t.rotation))
            for a, t in zip(aligned, truth, strict=True)
        ]
    return ReconstructionScores(
        registered_images=reconstruction.num_reg_images(),
        gt_images=len(gt.views),
        aligned_images=len(names),
        centre_error_median=float(np.median(centre_errors)),
        centre_error_max=float(np.max(centre_errors)),
        rotation_error_median=float(np.median(rotation_errors)),
        rotation_error_max=float(np.max(rotation_errors)),
        mean_track_length=float(reconstruction.compute_mean_track_length()),
        mean_reprojection_error=float(reconstruction.compute_mean_reprojection_error()),
        num_points3D=reconstruction.num_points3D(),
    )

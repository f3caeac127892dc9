"""``scnet-sfm demo WORKSPACE``: the whole chain on a rendered scene whose cameras are known.

No download and no data of one's own: :func:`demo` renders a small textured scene (planes and
boxes carrying the photos that ship with scikit-image, :mod:`scnet_sfm.data.rendered`'s
renderer) seen by cameras on an arc, runs :func:`scnet_sfm.pipeline.run` on it (extract,
match with mutual nearest neighbours, verify with the shipped SC-Net weights, map) with a
rerun recording, and scores the model against the true cameras::

    WORKSPACE/scene/images/   the rendered views
    WORKSPACE/scene/gt.json   their true cameras (what ``scnet-sfm evaluate --gt`` reads)
    WORKSPACE/demo.rrd        the recording (open it with ``rerun WORKSPACE/demo.rrd``)
    WORKSPACE/...             run's workspace: database.db, sparse/0, run.json

A second call resumes like ``run``: the scene is rendered once.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap

from . import viz
from .data.rendered import (
    SCENE_DEPTH,
    RenderOptions,
    View,
    load_textures,
    random_scene,
)
from .data.scene_folder import GT_NAME, IMAGES_NAME, write_views
from .evaluate import ReconstructionScores, evaluate_reconstruction, load_ground_truth
from .extract import ExtractionOptions
from .match import MatchingOptions
from .pipeline import RunOptions, RunReport, run
from .verify import VerifyRun

SCENE_DIR = "scene"
RECORDING_NAME = "demo.rrd"


@dataclass(frozen=True)
class DemoOptions:
    """The demo scene: small enough to run in well under 2 minutes on 2 CPU cores.

    Attributes:
        num_views: cameras, evenly spaced on an arc around the scene centre.
        arc_deg: the arc's angle; neighbours are ``arc_deg / (num_views - 1)`` apart.
        image_size: (width, height) of the views.
        horizontal_fov_deg: every camera's field of view.
        seed: the scene's layout, textures and photometric changes depend on it alone.
    """

    num_views: int = 8
    arc_deg: float = 50.0
    image_size: tuple[int, int] = (480, 360)
    horizontal_fov_deg: float = 55.0
    seed: int = 0

    def render_options(self) -> RenderOptions:
        # Mild photometric changes and no zoom: the demo shows the chain, not its limits.
        return RenderOptions(
            image_size=self.image_size,
            repeated_texture_probability=0.0,
            blur_sigma_px=(0.0, 0.5),
            noise_std=(0.0, 2.0),
        )

    def run_options(self) -> RunOptions:
        # The `loose` preset's matching (SC-Net prunes the extra outliers); one camera.
        return RunOptions(
            extraction=ExtractionOptions(single_camera=True),
            matching=MatchingOptions(mutual_nn=True),
        )


@dataclass(frozen=True)
class DemoReport:
    """The run's report, the recording written and the largest model against the truth."""

    workspace: str
    recording: str | None
    run: RunReport
    scores: ReconstructionScores

    def to_dict(self) -> dict:
        return {
            "workspace": self.workspace,
            "recording": self.recording,
            "run": self.run.to_dict(),
            "scores": asdict(self.scores),
        }

    def summary(self) -> str:
        scores = self.scores
        lines = [
            self.run.summary(),
            f"demo: {scores.registered_images} of {scores.gt_images} images registered",
            f"  camera centres off by {scores.centre_error_median:.3f} (median), "
            f"{scores.centre_error_max:.3f} (max) scene units; the cameras stand "
            f"{SCENE_DEPTH:g} units from the scene centre",
            f"  camera rotations off by {scores.rotation_error_median:.2f} deg (median), "
            f"{scores.rotation_error_max:.2f} deg (max)",
        ]
        if self.recording is not None:
            lines.append(f"recording: {self.recording} (open it with `rerun {self.recording}`)")
        return "\n".join(lines)


def demo(
    workspace: str | Path,
    options: DemoOptions | None = None,
    *,
    verify_run: VerifyRun | None = None,
    record: bool = True,
    progress: bool = True,
) -> DemoReport:
    """Render the demo scene into ``workspace`` (once), run the chain on it, score the model.

    ``verify_run`` gives SC-Net's device and threads; ``record`` writes ``demo.rrd`` (a
    recording that exists is kept and the new one numbered, as :func:`scnet_sfm.viz.recording`
    does).
    """
    options = options or DemoOptions()
    workspace = Path(workspace)
    scene = workspace / SCENE_DIR
    if not (scene / GT_NAME).is_file():
        render_demo_scene(scene, options)
    with viz.recording(
        workspace / RECORDING_NAME if record else None, name="scnet-sfm demo"
    ) as opened:
        report = run(
            scene / IMAGES_NAME,
            workspace,
            options.run_options(),
            opened,
            verify_run=verify_run,
            progress=progress,
        )
        recording = str(opened.path) if opened is not None else None
    largest = max(report.reconstruct.models, key=lambda model: model.registered_images)
    truth = load_ground_truth(scene / GT_NAME)
    scores = evaluate_reconstruction(pycolmap.Reconstruction(largest.path), truth)
    return DemoReport(str(workspace), recording, report, scores)


def arc_views(options: DemoOptions) -> list[View]:
    """Cameras on an arc of radius SCENE_DEPTH about the scene centre, each looking at it,
    alternately a little above and below the horizontal: pycolmap's similarity alignment
    (the pose error) refuses coplanar camera centres."""
    width, height = options.image_size
    focal = width / 2 / math.tan(math.radians(options.horizontal_fov_deg) / 2)
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    target = np.array([0.0, 0.0, SCENE_DEPTH])
    views = []
    angles = np.radians(np.linspace(-1, 1, options.num_views) * options.arc_deg / 2)
    for index, angle in enumerate(angles):
        height = 0.05 * (-1) ** index
        center = target + SCENE_DEPTH * np.array([math.sin(angle), height, -math.cos(angle)])
        forward = (target - center) / np.linalg.norm(target - center)
        right = np.cross([0.0, 1.0, 0.0], forward)  # image y points down
        right /= np.linalg.norm(right)
        rotation = np.stack([right, np.cross(forward, right), forward])
        views.append(View(K, rotation, -rotation @ center))
    return views


def render_demo_scene(folder: Path, options: DemoOptions) -> None:
    """Write the views into ``folder/images`` and their cameras into ``folder/gt.json``."""
    rng = np.random.default_rng(options.seed)
    render = options.render_options()
    fov = math.radians(options.horizontal_fov_deg)
    patches = random_scene(rng, load_textures(render), render, fov)
    views = arc_views(options)
    names = [f"view_{index:02d}.png" for index in range(len(views))]
    write_views(folder, patches, views, names, render, rng)

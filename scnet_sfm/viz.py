"""Rerun recordings of verification and mapping.

Importing this module starts nothing; rerun-sdk (Python >= 3.11) is imported only when a
recording opens. ``recording(path, spawn=...)`` yields a :class:`Recording`;
:class:`PairLogger` is the ``on_pair`` callback of ``verify_database``;
:func:`log_reconstruction` logs a sparse model. On close the recording gets a blueprint with
one tab per logged part.

Entities and timelines:

- ``verify/pair/image``: the two images side by side (JPEG); ``verify/pair/frames``: their
  outlines; ``verify/pair/keypoints``: both ends of every match, green for inliers and red
  for rejected matches, labelled with the match's SC-Net logit (shown on hover);
  ``verify/pair/inliers`` and ``verify/pair/rejected``: lines for up to ``max_lines`` matches
  of each kind; ``verify/info``: names and counts; ``verify/scores/pair`` and
  ``verify/scores/all``: histograms of the pair's logits and of every pair scored so far.
  Timeline ``pair``: the pair's position in the verification order.
  Without an image folder no picture is logged and the matches are drawn over the outlines
  only; an image file that cannot be read leaves its half of the picture black.
- ``reconstruction/<model>/cameras/<image name>``: the camera pose (``Transform3D``, camera
  from world) with a ``Pinhole`` and the image (JPEG) below it; ``reconstruction/<model>/points``:
  coloured points. Timeline ``registration``: the registration order; each point appears at
  the step where its second image registered and stays (the 3D view shows all steps up to
  the cursor). Models read back from disk have no registration order: image id order is used.

Memory stays bounded: pairs are a deterministic sample (every k-th scored pair, k chosen so
that at most ``max_pairs`` are logged), images are decoded through a small cache and
downscaled, and the recording streams to its sinks as it goes.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import os
import sys
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import colmap
from .errors import VizError
from .inputs import MIN_CORRESPONDENCES
from .two_view import rows_in

APPLICATION_ID = "scnet-sfm"
INLIER_COLOR = (40, 200, 60)
REJECTED_COLOR = (230, 40, 40)
# Fixed histogram bins over SC-Net logits, so that the running histogram has constant size;
# logits beyond the range fall into the end bins.
LOGIT_BIN_EDGES = np.linspace(-10.0, 10.0, 41)
LOGIT_BIN_CENTERS = (LOGIT_BIN_EDGES[:-1] + LOGIT_BIN_EDGES[1:]) / 2
_JPEG_QUALITY = 85
_LINE_WIDTH_POINTS = 0.75  # on-screen widths, independent of the zoom
_KEYPOINT_RADIUS_POINTS = 1.5
_IMAGE_CACHE_SIZE = 8  # decoded images kept; consecutive pairs mostly share one image


@dataclass
class Recording:
    """An open rerun recording: the stream, the file it writes (None: a viewer only) and the
    blueprint views logged parts ask for."""

    stream: Any
    path: Path | None = None
    views: list[tuple[str, Callable[[Any], Any]]] = field(default_factory=list)

    def add_view(self, name: str, make_view: Callable[[Any], Any]) -> None:
        """Add a blueprint tab once: ``make_view(rrb)`` builds it."""
        if name not in {view_name for view_name, _ in self.views}:
            self.views.append((name, make_view))


@contextlib.contextmanager
def recording(
    path: str | Path | None, *, spawn: bool = False, name: str = APPLICATION_ID
) -> Iterator[Recording | None]:
    """Open a recording that writes ``path`` (an .rrd file) and/or streams to a spawned viewer.

    Yields None when neither is asked for, so callers can always use ``with``. An existing
    file is never replaced: the recording goes to the first free ``<stem>.1.rrd``,
    ``<stem>.2.rrd``, ... beside it, with a note on stderr (a resumed run would otherwise
    lose what the first one recorded). ``spawn`` without a display writes only the file (with
    a note on stderr), or raises VizError when there is no file either.
    """
    if path is None and not spawn:
        yield None
        return
    path = free_path(Path(path)) if path is not None else None
    rr = _import_rerun()
    stream = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
    stream.send_recording_name(name)
    sinks = []
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(path)))
    if spawn:
        sinks.extend(_viewer_sinks(stream, rr, has_file=path is not None))
    stream.set_sinks(*sinks)
    opened = Recording(stream, path)
    try:
        yield opened
    finally:
        _send_blueprint(opened)
        stream.flush()
        stream.disconnect()


def free_path(path: Path) -> Path:
    """``path`` when no file is there, else the first free numbered name beside it."""
    if path.is_dir():
        raise VizError(
            f"the recording must be a file (e.g. {path / 'run.rrd'}): {path} is a folder"
        )
    if not path.exists():
        return path
    names = (path.with_name(f"{path.stem}.{i}{path.suffix}") for i in itertools.count(1))
    numbered = next(name for name in names if not name.exists())
    print(f"{path} exists and is kept: recording to {numbered}", file=sys.stderr)
    return numbered


def _import_rerun():
    try:
        import rerun
    except ImportError as error:
        raise VizError(
            "rerun recordings need rerun-sdk (Python >= 3.11): pip install 'rerun-sdk>=0.41'"
        ) from error
    return rerun


def _viewer_sinks(stream, rr, *, has_file: bool) -> list:
    if not _has_display():
        if not has_file:
            raise VizError("--spawn needs a display; pass --rerun FILE.rrd to record instead")
        print("no display: not opening a viewer (open the .rrd with `rerun FILE`)", file=sys.stderr)
        return []
    stream.spawn(connect=False)
    return [rr.GrpcSink()]


def _has_display() -> bool:
    # macOS and Windows always have one; elsewhere an X11 or Wayland session is needed.
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _send_blueprint(opened: Recording) -> None:
    if not opened.views:
        return
    import rerun.blueprint as rrb

    tabs = [make_view(rrb) for _, make_view in opened.views]
    opened.stream.send_blueprint(rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False))


# --------------------------------------------------------------------------- images


@dataclass(frozen=True)
class ImageInfo:
    """An image of the database: its file name and its camera's size in pixels."""

    name: str
    width: int
    height: int


def image_infos(database: str | Path) -> dict[int, ImageInfo]:
    """Name and camera size of every image of a database, by image id (read-only)."""
    with colmap.open_read_only(database) as reader:
        cameras = reader.cameras()
        return {
            image_id: ImageInfo(name, cameras[camera_id].width, cameras[camera_id].height)
            for image_id, (name, camera_id) in reader.images().items()
        }


class ImageSource:
    """Images of a folder downscaled to a longest side, decoded through a small LRU cache.

    Sizes come from the camera (what keypoints refer to), so a picture is resized to exactly
    the scaled camera size and keypoints map onto it by one factor.
    """

    def __init__(self, image_dir: str | Path | None, max_side: int) -> None:
        self.image_dir = Path(image_dir) if image_dir is not None else None
        self.max_side = max_side
        # Pairs share images: each is decoded once while it is in use.
        self._decoded = functools.lru_cache(maxsize=_IMAGE_CACHE_SIZE)(self._read)

    def scale(self, width: int, height: int) -> float:
        return min(1.0, self.max_side / max(width, height, 1))

    def scaled_size(self, width: int, height: int) -> tuple[int, int]:
        scale = self.scale(width, height)
        return max(1, round(width * scale)), max(1, round(height * scale))

    def pixels(self, name: str, width: int, height: int) -> np.ndarray | None:
        """(h, w, 3) BGR uint8 at the scaled camera size; None if missing or unreadable."""
        if self.image_dir is None:
            return None
        return self._decoded(self.image_dir / name, self.scaled_size(width, height))

    @staticmethod
    def _read(path: Path, size: tuple[int, int]) -> np.ndarray | None:
        import cv2

        pixels = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if pixels is None:
            return None
        return cv2.resize(pixels, size, interpolation=cv2.INTER_AREA)


def encode_jpeg(pixels: np.ndarray) -> bytes:
    """JPEG bytes of a BGR image (recordings keep images compressed, never raw arrays)."""
    import cv2

    ok, buffer = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
    if not ok:
        raise VizError("OpenCV could not encode an image as JPEG")
    return buffer.tobytes()


def _encoded_image(rr, pixels: np.ndarray):
    return rr.EncodedImage(contents=encode_jpeg(pixels), media_type="image/jpeg")


# --------------------------------------------------------------------------- verification


def logit_histogram(logits: np.ndarray) -> np.ndarray:
    """Counts of logits in ``LOGIT_BIN_EDGES`` bins, the outermost bins open-ended."""
    clipped = np.clip(logits, LOGIT_BIN_EDGES[0], LOGIT_BIN_EDGES[-1])
    return np.histogram(clipped, bins=LOGIT_BIN_EDGES)[0]


class PairLogger:
    """``on_pair`` callback of ``verify_database`` that logs a sample of the decided pairs.

    Every k-th decided pair is logged, k = ceil(pairs with enough matches / ``max_pairs``), so
    that at most ``max_pairs`` pairs are logged whatever the database size (fewer when a
    resumed run skips pairs). The running histogram covers every pair the network scored; a
    pair the cascade decided without it is logged with its matches and verdict, and an empty
    score chart. Call ``finish()`` after verification to log the final histogram.

    Args:
        opened: the recording.
        database: the database being verified (read once here, for names and sizes).
        image_dir: the images; None logs the matches over the image outlines only.
        max_pairs: most pairs logged; 0 logs only the histogram.
        max_lines: most lines drawn per pair for inliers, and as many for rejected matches
            (evenly spaced in match order): thousands of lines would cover the picture. The
            keypoints of every match are logged, each labelled with its logit.
        max_image_side: longest side of each image in the side-by-side picture.
    """

    def __init__(
        self,
        opened: Recording,
        database: str | Path,
        image_dir: str | Path | None = None,
        *,
        max_pairs: int = 100,
        max_lines: int = 300,
        max_image_side: int = 1024,
    ) -> None:
        if max_pairs < 0 or max_lines < 0:
            raise VizError(f"max_pairs and max_lines must be >= 0, got {max_pairs}, {max_lines}")
        self.max_lines = max_lines
        self._rr = _import_rerun()
        self._opened = opened
        self._stream = opened.stream
        self._infos = image_infos(database)
        self._images = ImageSource(image_dir, max_image_side)
        with colmap.open_read_only(database) as reader:
            total = reader.num_matched_pairs(MIN_CORRESPONDENCES)
        self.stride = math.ceil(total / max_pairs) if max_pairs and total else 0
        self.seen = 0
        self.logged = 0
        self._histogram = np.zeros(len(LOGIT_BIN_EDGES) - 1, dtype=np.int64)
        opened.add_view("verify", _verify_view)

    def __call__(self, item, logits: np.ndarray | None, geometry) -> None:
        index = self.seen
        self.seen += 1
        if logits is not None:
            self._histogram += logit_histogram(logits)
        if not self.stride or index % self.stride:
            return
        self._stream.set_time("pair", sequence=index)
        self._log_pair(item, logits, geometry)
        self._log_histogram()
        self.logged += 1

    def graph(self, decision) -> None:
        """``on_graph`` callback: the view graph, kept pairs green and rejected ones red."""
        log_view_graph(self._opened, decision, {i: info.name for i, info in self._infos.items()})

    def finish(self) -> None:
        """Log the histogram of all scored pairs at the last pair's position."""
        if self.seen:
            self._stream.set_time("pair", sequence=self.seen - 1)
            self._log_histogram()

    def _log_histogram(self) -> None:
        chart = self._rr.BarChart(self._histogram, abscissa=LOGIT_BIN_CENTERS)
        self._stream.log("verify/scores/all", chart)

    def _log_pair(self, item, logits: np.ndarray | None, geometry) -> None:
        rr, stream, pair = self._rr, self._stream, item.pair
        info1, info2 = self._infos[pair.image_id1], self._infos[pair.image_id2]
        size1 = self._images.scaled_size(info1.width, info1.height)
        size2 = self._images.scaled_size(info2.width, info2.height)
        picture = self._side_by_side(info1, info2, size1, size2)
        if picture is not None:
            stream.log("verify/pair/image", _encoded_image(rr, picture))
        frames = rr.Boxes2D(
            mins=[[0, 0], [size1[0], 0]], sizes=[size1, size2], labels=[info1.name, info2.name]
        )
        stream.log("verify/pair/frames", frames)
        # Both ends of every match in the side-by-side picture's pixels.
        scale1 = self._images.scale(info1.width, info1.height)
        scale2 = self._images.scale(info2.width, info2.height)
        offset = np.array([size1[0], 0])
        points1 = item.keypoints1[pair.matches[:, 0]] * scale1
        points2 = item.keypoints2[pair.matches[:, 1]] * scale2 + offset
        ends = np.stack([points1, points2], axis=1)
        inliers = inlier_mask(pair.matches, geometry)
        verdict = "rejected" if geometry is None else _config_name(geometry)
        if logits is None:  # decided by the cascade: no scores to label or count
            labels = np.full(len(inliers), "no score")
            counts = np.zeros(len(LOGIT_BIN_CENTERS), dtype=np.int64)
            verdict += ", decided without the network"
        else:
            labels, counts = np.char.mod("%.2f", logits), logit_histogram(logits)
        drawn = self._log_matches(ends, inliers, labels)
        stream.log("verify/scores/pair", rr.BarChart(counts, abscissa=LOGIT_BIN_CENTERS))
        stream.log(
            "verify/info",
            rr.TextDocument(
                f"{info1.name} - {info2.name}: {int(inliers.sum())} inliers of {len(inliers)} "
                f"matches ({verdict}); lines drawn: {drawn[0]} inliers, {drawn[1]} rejected"
            ),
        )

    def _log_matches(
        self, ends: np.ndarray, inliers: np.ndarray, labels: np.ndarray
    ) -> tuple[int, int]:
        """Keypoints of every match (labelled with its logit) and lines for at most
        ``max_lines`` inliers and rejected matches each; returns the lines drawn."""
        rr, stream = self._rr, self._stream
        colors = np.where(inliers[:, None], INLIER_COLOR, REJECTED_COLOR).astype(np.uint8)
        stream.log(
            "verify/pair/keypoints",
            rr.Points2D(
                ends.reshape(-1, 2),
                colors=np.repeat(colors, 2, axis=0),
                labels=np.repeat(labels, 2),
                show_labels=False,
                radii=rr.Radius.ui_points(_KEYPOINT_RADIUS_POINTS),
            ),
        )
        drawn = []
        for entity, keep, color in (
            ("verify/pair/inliers", inliers, INLIER_COLOR),
            ("verify/pair/rejected", ~inliers, REJECTED_COLOR),
        ):
            shown = _evenly_spaced(np.flatnonzero(keep), self.max_lines)
            lines = rr.LineStrips2D(
                ends[shown],
                radii=rr.Radius.ui_points(_LINE_WIDTH_POINTS),
                colors=color,
                labels=labels[shown],
                show_labels=False,
            )
            stream.log(entity, lines)
            drawn.append(len(shown))
        return drawn[0], drawn[1]

    def _side_by_side(self, info1, info2, size1, size2) -> np.ndarray | None:
        if self._images.image_dir is None:
            return None
        canvas = np.zeros((max(size1[1], size2[1]), size1[0] + size2[0], 3), dtype=np.uint8)
        for info, offset in ((info1, 0), (info2, size1[0])):
            pixels = self._images.pixels(info.name, info.width, info.height)
            if pixels is not None:
                canvas[: pixels.shape[0], offset : offset + pixels.shape[1]] = pixels
        return canvas


@contextlib.contextmanager
def pair_logger(
    opened: Recording | None,
    database: str | Path,
    image_dir: str | Path | None = None,
    *,
    max_pairs: int = 100,
) -> Iterator[PairLogger | None]:
    """A :class:`PairLogger` for ``verify_database(..., on_pair=...)``, finished on exit;
    None when there is no recording."""
    if opened is None:
        yield None
        return
    logger = PairLogger(opened, database, image_dir, max_pairs=max_pairs)
    yield logger
    logger.finish()


def _evenly_spaced(indices: np.ndarray, limit: int) -> np.ndarray:
    """At most ``limit`` of ``indices``, evenly spaced (deterministic)."""
    if len(indices) <= limit:
        return indices
    return indices[np.linspace(0, len(indices) - 1, limit).round().astype(int)]


def inlier_mask(matches: np.ndarray, geometry) -> np.ndarray:
    """Which raw matches (M, 2) are among the geometry's inlier matches (all False for None)."""
    if geometry is None or len(geometry.inlier_matches) == 0:
        return np.zeros(len(matches), dtype=bool)
    return rows_in(matches, np.asarray(geometry.inlier_matches))


def _config_name(geometry) -> str:
    import pycolmap

    return pycolmap.TwoViewGeometryConfiguration(geometry.config).name


def _verify_view(rrb):
    return rrb.Vertical(
        rrb.Spatial2DView(origin="verify/pair", name="matches"),
        rrb.Horizontal(
            rrb.BarChartView(origin="verify/scores/pair", name="logits of this pair"),
            rrb.BarChartView(origin="verify/scores/all", name="logits of all pairs"),
            rrb.TextDocumentView(origin="verify/info", name="pair"),
        ),
        row_shares=[3, 1],
        name="verify",
    )


# --------------------------------------------------------------------------- view graph

_KEPT_COLOR = (40, 200, 80)
_REJECTED_COLOR = (230, 40, 40)
_RECOVERED_COLOR = (40, 120, 230)
_DISPUTED_COLOR = (250, 160, 0)
# verify.graph.RECOVERED, written out: importing scnet_sfm.verify here would load torch.
_RECOVERED = "recovered"


def log_view_graph(opened: Recording, decision, names: dict[int, str]) -> None:
    """The view-graph stage's decision: images as labelled nodes on a circle (in name order),
    kept pairs as green edges, rejected pairs as red edges labelled with the reason, the
    pairs it recovered (pairwise verification had rejected them) as blue edges, and over them
    the disputed pairs (two near-equal explanations of the graph decided them differently)
    as wide orange ones."""
    rr = _import_rerun()
    ids = sorted({i for v in decision.verdicts for i in _pair_images(v.pair_id)}, key=names.get)
    angles = 2 * math.pi * np.arange(len(ids)) / max(len(ids), 1)
    position = dict(zip(ids, np.c_[np.sin(angles), -np.cos(angles)] * 100, strict=True))
    stream = opened.stream
    stream.log(
        "verify/graph/images",
        rr.Points2D([position[i] for i in ids], labels=[names[i] for i in ids], radii=1.5),
        static=True,
    )
    groups = {
        "kept": [v for v in decision.verdicts if v.kept and v.reason != _RECOVERED],
        "recovered": [v for v in decision.verdicts if v.reason == _RECOVERED],
        "rejected": [v for v in decision.verdicts if not v.kept],
        "disputed": [v for v in decision.verdicts if v.pair_id in decision.disputed],
    }
    colors = {
        "kept": _KEPT_COLOR,
        "recovered": _RECOVERED_COLOR,
        "rejected": _REJECTED_COLOR,
        "disputed": _DISPUTED_COLOR,
    }
    radii = {"kept": 0.4, "recovered": 0.4, "rejected": 0.8, "disputed": 1.2}
    for path, verdicts in groups.items():
        strips = [[position[i] for i in _pair_images(v.pair_id)] for v in verdicts]
        labels = [v.reason for v in verdicts] if path == "rejected" else None
        stream.log(
            f"verify/graph/{path}",
            rr.LineStrips2D(strips, colors=colors[path], labels=labels, radii=radii[path]),
            static=True,
        )
    opened.add_view(
        "view graph", lambda rrb: rrb.Spatial2DView(origin="verify/graph", name="view graph")
    )


def _pair_images(pair_id: int) -> tuple[int, int]:
    import pycolmap

    return pycolmap.pair_id_to_image_pair(pair_id)


# --------------------------------------------------------------------------- reconstruction


def log_reconstruction(
    opened: Recording,
    reconstruction,
    image_dir: str | Path | None,
    *,
    name: str = "0",
    max_image_side: int = 640,
) -> None:
    """Log a sparse model: cameras with poses and images, coloured points, registration order.

    ``reconstruction.reg_image_ids()`` is in registration order for a model fresh from
    pycolmap's incremental mapper; for one read from disk it is in image id order.
    """
    rr = _import_rerun()
    stream, root = opened.stream, f"reconstruction/{name}"
    stream.log(root, rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
    order = list(reconstruction.reg_image_ids())
    points_by_step = _points_by_step(reconstruction, order)
    images = ImageSource(image_dir, max_image_side)
    depth = _frustum_depth(reconstruction, order)
    for step, image_id in enumerate(order):
        stream.set_time("registration", sequence=step)
        _log_camera(rr, stream, root, reconstruction.images[image_id], images, depth)
        point_ids = points_by_step.get(step)
        if point_ids:
            points = [reconstruction.points3D[i] for i in point_ids]
            stream.log(
                f"{root}/points",
                rr.Points3D([p.xyz for p in points], colors=[p.color for p in points]),
            )
    opened.add_view(root, lambda rrb: _reconstruction_view(rrb, root, name))


def _log_camera(rr, stream, root: str, image, images: ImageSource, depth: float) -> None:
    camera = image.camera
    entity = f"{root}/cameras/{rr.escape_entity_path_part(image.name)}"
    pose = image.cam_from_world()
    stream.log(
        entity,
        rr.Transform3D(
            translation=pose.translation,
            quaternion=rr.Quaternion(xyzw=pose.rotation.quat),
            relation=rr.TransformRelation.ChildFromParent,
        ),
    )
    # Pinhole has no distortion: the camera is shown through its calibration matrix only.
    scale = images.scale(camera.width, camera.height)
    calibration = camera.calibration_matrix()
    calibration[:2] *= scale
    width, height = images.scaled_size(camera.width, camera.height)
    stream.log(
        entity,
        rr.Pinhole(
            image_from_camera=calibration,
            resolution=[width, height],
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=depth,
        ),
    )
    pixels = images.pixels(image.name, camera.width, camera.height)
    if pixels is not None:
        stream.log(f"{entity}/image", _encoded_image(rr, pixels))


def _frustum_depth(reconstruction, image_ids: list[int]) -> float:
    """Where to draw the image planes: a tenth of the extent of the camera centres, since a
    model's scale is arbitrary (falls back to 1 for a single camera)."""
    centers = np.array([reconstruction.images[i].projection_center() for i in image_ids])
    extent = float(np.linalg.norm(centers.max(axis=0) - centers.min(axis=0))) if len(centers) else 0
    return 0.1 * extent if extent > 0 else 1.0


def _points_by_step(reconstruction, order: list[int]) -> dict[int, list[int]]:
    """Point ids by the registration step at which their second image registered (when the
    point could first be triangulated)."""
    step_of = {image_id: step for step, image_id in enumerate(order)}
    by_step: dict[int, list[int]] = {}
    for point_id, point in reconstruction.points3D.items():
        steps = sorted({step_of[element.image_id] for element in point.track.elements})
        by_step.setdefault(steps[min(1, len(steps) - 1)], []).append(point_id)
    return by_step


def _reconstruction_view(rrb, root: str, name: str):
    # The whole past of the registration timeline stays visible, so points accumulate as
    # images register instead of showing only the latest step's new points.
    history = rrb.VisibleTimeRange(
        "registration",
        start=rrb.TimeRangeBoundary.infinite(),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )
    return rrb.Spatial3DView(origin=root, name=f"model {name}", time_ranges=history)

"""The view-graph benchmark (issue 13): what the graph stage removes, what it keeps, and what
the mappers make of it, for COLMAP, pairwise scnet-sfm and both with the graph stage.

``pipelines/bench_graph.py`` is a thin driver over this module. Per scene
(:class:`BenchScene`: a rendered doppelganger ring or street of repeated facades, the Photo
Tourism mix, a Strecha scene, a photo collection labelled by COLMAP's own model of it, or the
images of several of these in one database, :func:`collection_scene`),
:func:`raw_databases` makes and caches the raw matches (``ratio``: COLMAP's ratio test and
cross check; ``mnn``: mutual nearest neighbours). Each raw database is verified by every method
of :data:`METHODS` on a fresh copy:

- ``colmap``: COLMAP's verification (``baselines.colmap_verification``);
- ``scnet``: ``verify_database`` pairwise (``use_graph=False``);
- ``scnet+graph``: ``verify_database`` with the view-graph stage (``use_graph=True``);
- ``colmap+graph``: COLMAP's verification, then ``verify_view_graph``: what the stage gives
  COLMAP alone;
- ``oracle``: COLMAP's verification less every pair the labels call wrong or not true
  (:func:`keep_true_pairs`): what a perfect graph stage would leave, the reference of the
  mappers' camera errors.

Figures (:class:`MethodResult`), pair labels by scene kind:

- wrong pairs: verified pairs whose inlier precision against the ground truth is below
  ``EvaluateOptions.bad_precision`` (evaluate's bad-pair rule; rendered, Strecha and pseudo
  scenes), or verified pairs of two different landmarks (Photo Tourism, :func:`landmark_of`);
  on a rendered scene also every verified pair that does not truly overlap: a street's
  cameras move along the facade, so matches of the same windows in other bays can lie near
  the true epipolar lines and pass the precision test while they join different places;
- true pairs kept: verified pairs that are true (the renderer's ``pairs.json``; every Strecha
  pair; same-landmark Photo Tourism pairs; pairs of a pseudo scene that share points in its
  model, :func:`pseudo_scene`) and not wrong;
- in a collection, a pair across two of its scenes is wrong, and a pair within one is judged
  as that scene judges it (:func:`judge_collection`); a collection is not mapped;
- both are shown against COLMAP's on the same raw database (:func:`results_table`);
- pose AUC@5 where there is ground truth, the graph stage's seconds, and per mapper
  (incremental and global) and mapping seed (``BenchOptions.mapping_seeds``: both mappers vary
  from run to run, docs/benchmarks.md) the registered images of the largest model and, with
  ground truth, its median / max camera-centre error after a Sim(3) alignment. A database
  that cannot be mapped gets its reason in place of a model. The table shows, per mapper, the
  fewest images registered and the median over seeds of the median error / the largest error
  of any seed.

Every (scene, matching, method) result is cached as JSON under ``<work>/results/`` (written
whole, so a kill leaves none half-written) and reused while its :func:`cache_key` matches:
a re-run after a kill only does what is missing, and more mapping seeds (or mappings made
under other reconstruct options, :data:`MAPPING_SETTINGS`) only map the verified database
again.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import re
import shutil
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from itertools import combinations
from pathlib import Path

import numpy as np

from . import baselines, colmap
from . import evaluate as ev
from . import verify as verify_package
from .errors import ConfigError, ScnetError
from .extract import ExtractionOptions, extract_features
from .match import MatchingOptions
from .reconstruct import MAPPERS, ReconstructOptions, reconstruct
from .two_view import GeometryOptions
from .verify import VerifyOptions, VerifyRun, verify_database, verify_view_graph
from .verify import graph as graph_module
from .verify.graph import GraphOptions

KINDS = ("rendered", "phototourism", "strecha", "pseudo", "collection")
# A collection image is named <scene name><COLLECTION_SEPARATOR><its name in that scene>.
COLLECTION_SEPARATOR = "__"
MATCHINGS = ("ratio", "mnn")
METHODS = ("colmap", "scnet", "scnet+graph", "colmap+graph", "oracle")
_LANDMARK = re.compile(r"^(.+?)_\d+(?:_|$)")


# --------------------------------------------------------------------------- scenes and labels


def landmark_of(name: str) -> str:
    """The landmark of a Photo Tourism photo: its file name before the first ``_<digits>``
    part (``piazza_san_marco_06795901_3725050516.jpg`` -> ``piazza_san_marco``); a name
    without one is its own landmark (its stem)."""
    stem = Path(name).name.rsplit(".", 1)[0] if "." in Path(name).name else Path(name).name
    found = _LANDMARK.match(stem)
    return found.group(1) if found else stem


@dataclass(frozen=True)
class BenchScene:
    """One scene of the benchmark.

    Attributes:
        name: unique name (the cache folders are named after it).
        kind: one of :data:`KINDS`; says how pairs are labelled.
        image_dir: the images.
        gt_path: gt.json (rendered, Strecha) or a COLMAP model folder (pseudo); None for
            Photo Tourism.
        true_pairs: the image-name pairs that truly overlap (sorted tuples); None: every pair
            is true (Strecha) or the landmarks say (Photo Tourism).
        extraction: SIFT extraction settings.
        members: the scenes whose images a collection holds (:func:`collection_scene`).
    """

    name: str
    kind: str
    image_dir: Path
    gt_path: Path | None = None
    true_pairs: frozenset[tuple[str, str]] | None = None
    extraction: ExtractionOptions = field(default_factory=ExtractionOptions)
    members: tuple[BenchScene, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"scene kind must be one of {KINDS}, got {self.kind!r}")
        if self.kind not in ("phototourism", "collection") and self.gt_path is None:
            raise ConfigError(f"a {self.kind} scene needs gt.json or a ground-truth model")
        if (self.kind == "collection") != bool(self.members):
            raise ConfigError("a collection, and only a collection, has member scenes")

    def is_true_pair(self, name1: str, name2: str) -> bool:
        if self.kind == "collection":
            (member1, own1), (member2, own2) = self.member_of(name1), self.member_of(name2)
            return member1 is member2 and member1.is_true_pair(own1, own2)
        if self.kind == "phototourism":
            return landmark_of(name1) == landmark_of(name2)
        if self.true_pairs is None:
            return True
        return tuple(sorted((name1, name2))) in self.true_pairs

    def member_of(self, name: str) -> tuple[BenchScene, str]:
        """A collection image's scene and its name there."""
        scene_name, _, own = name.partition(COLLECTION_SEPARATOR)
        for member in self.members:
            if member.name == scene_name:
                return member, own
        raise ConfigError(f"{name!r} is not an image of collection {self.name!r}")


def rendered_scene(work: Path, seed: int, num_threads: int = -1, options=None) -> BenchScene:
    """The doppelganger ring of ``seed`` (``data.doppelganger.write_scene``), rendered once
    into ``<work>/scenes/rendered-<seed>`` (under a temporary name until complete)."""
    from .data.doppelganger import SceneOptions

    return _rendered(work, f"rendered-{seed}", options or SceneOptions(seed=seed), num_threads)


def street_scene(work: Path, seed: int, num_threads: int = -1, options=None) -> BenchScene:
    """The street of repeated facades of ``seed`` (``data.doppelganger.StreetOptions``),
    rendered once into ``<work>/scenes/street-<seed>``."""
    from .data.doppelganger import StreetOptions

    return _rendered(work, f"street-{seed}", options or StreetOptions(seed=seed), num_threads)


def _rendered(work: Path, name: str, options, num_threads: int) -> BenchScene:
    from .data.doppelganger import PAIRS_NAME, write_scene

    folder = work / "scenes" / name
    if not (folder / PAIRS_NAME).is_file():
        partial = folder.with_name(f"{folder.name}.partial")
        shutil.rmtree(partial, ignore_errors=True)
        write_scene(partial, options)
        shutil.rmtree(folder, ignore_errors=True)
        partial.replace(folder)
    true_pairs = frozenset(tuple(p) for p in json.loads((folder / PAIRS_NAME).read_text()))
    return BenchScene(
        name,
        "rendered",
        folder / "images",
        folder / "gt.json",
        true_pairs,
        ExtractionOptions(single_camera=True, device="cpu", num_threads=num_threads),
    )


def phototourism_scene(
    image_dir: Path, max_image_size: int = 1024, num_threads: int = -1
) -> BenchScene:
    """The Photo Tourism mix: one camera per photo, images downscaled to ``max_image_size``."""
    extraction = ExtractionOptions(
        max_image_size=max_image_size, device="cpu", num_threads=num_threads
    )
    return BenchScene("phototourism", "phototourism", Path(image_dir), extraction=extraction)


def strecha_scenes(root: Path, num_threads: int = -1) -> list[BenchScene]:
    """Every scene folder (images/ + gt.json) under ``root``, at full size, one camera each."""
    folders = sorted(
        p for p in Path(root).iterdir() if (p / "gt.json").is_file() and (p / "images").is_dir()
    )
    if not folders:
        raise ConfigError(f"no scene folder with images/ and gt.json under {root}")
    extraction = ExtractionOptions(single_camera=True, device="cpu", num_threads=num_threads)
    return [
        BenchScene(p.name, "strecha", p / "images", p / "gt.json", extraction=extraction)
        for p in folders
    ]


def pseudo_scene(
    name: str, image_dir: Path, options: BenchOptions, extraction: ExtractionOptions
) -> BenchScene:
    """A scene whose ground truth is COLMAP's own reconstruction of it (pseudo ground truth):
    COLMAP's verification of its ratio-test matches and the incremental mapper's largest model,
    built once into ``<work>/scenes/<name>/pseudo-gt``. A pair is true when the model's two
    images share at least ``EvaluateOptions.min_overlap`` 3D points; images the model did not
    register are left out of every figure. The labels lean towards COLMAP's ratio-test
    verification, which made them."""
    model = options.work / "scenes" / name / "pseudo-gt"
    scene = BenchScene(name, "pseudo", Path(image_dir), model, extraction=extraction)
    if not model.is_dir():
        _build_pseudo_ground_truth(scene, options)
    return replace(scene, true_pairs=overlapping_pairs(ev.load_ground_truth(model)))


def pseudo_scenes(
    named_folders: Iterable[str], one_camera: bool, options: BenchOptions, max_image_size: int
) -> list[BenchScene]:
    """The :func:`pseudo_scene` of each ``NAME=FOLDER`` (:func:`named_folder`): one camera per
    photo, or one for all the frames of a video (``one_camera``)."""
    extraction = ExtractionOptions(
        max_image_size=max_image_size,
        single_camera=one_camera,
        device="cpu",
        num_threads=options.num_threads,
    )
    return [
        pseudo_scene(name, folder, options, extraction)
        for name, folder in map(named_folder, named_folders)
    ]


def collection_scene(
    members: Sequence[BenchScene], work: Path, max_image_size: int = 1024, num_threads: int = -1
) -> BenchScene:
    """Every image of ``members`` in one scene, as one unordered collection of photos of
    unrelated places: a pair across two members is wrong, a pair within one is judged as
    that member judges it. The images are links under ``<work>/scenes/collection/images``
    (made once, under a temporary name until complete), one camera per image (what COLMAP
    gives photos by default), downscaled to ``max_image_size``. A collection made of other
    scenes in the same ``work`` is an error: its raw databases are cached under its name."""
    names = [member.name for member in members]
    if len(members) < 2 or len(set(names)) != len(names):
        raise ConfigError(f"a collection needs two or more distinct scenes, got {names}")
    if any(COLLECTION_SEPARATOR in name for name in names):
        raise ConfigError(f"scene names of a collection cannot hold {COLLECTION_SEPARATOR!r}")
    folder = work / "scenes" / "collection" / "images"
    manifest = folder.with_name("members.json")
    made_of = {member.name: str(member.image_dir.resolve()) for member in members}
    if folder.is_dir():
        if not manifest.is_file() or json.loads(manifest.read_text()) != made_of:
            raise ConfigError(
                f"the collection in {folder.parent} holds other scenes than {names}: "
                "use another work folder, or delete that one"
            )
    else:
        partial = folder.with_name(f"{folder.name}.partial")
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir(parents=True)
        for member in members:
            for image in sorted(p for p in member.image_dir.iterdir() if p.is_file()):
                link = partial / f"{member.name}{COLLECTION_SEPARATOR}{image.name}"
                link.symlink_to(image.resolve())
        manifest.write_text(json.dumps(made_of, indent=1))
        partial.replace(folder)
    extraction = ExtractionOptions(
        max_image_size=max_image_size, device="cpu", num_threads=num_threads
    )
    return BenchScene(
        "collection", "collection", folder, extraction=extraction, members=tuple(members)
    )


def scene_ground_truth(scene: BenchScene) -> ev.GroundTruth | None:
    """The scene's ground truth; a collection's is its members', images named as in it
    (None where no member has any)."""
    if scene.kind != "collection":
        return ev.load_ground_truth(scene.gt_path) if scene.gt_path else None
    views, files = {}, []
    for member in scene.members:
        truth = scene_ground_truth(member)
        if truth is not None:
            prefix = f"{member.name}{COLLECTION_SEPARATOR}"
            views.update({prefix + name: view for name, view in truth.views.items()})
            files += truth.files
    return ev.GroundTruth(views, tuple(files)) if views else None


def named_folder(value: str) -> tuple[str, Path]:
    """``NAME=FOLDER`` of an existing folder, as the benchmarks' ``--pseudo`` options take."""
    name, separator, folder = value.partition("=")
    if not (separator and name and Path(folder).is_dir()):
        raise ConfigError(f"expected NAME=FOLDER of an existing folder, got {value!r}")
    return name, Path(folder)


def _build_pseudo_ground_truth(scene: BenchScene, options: BenchOptions) -> None:
    raw = raw_databases(scene, replace(options, matchings=("ratio",)))["ratio"]
    partial = scene.gt_path.with_name(f"{scene.gt_path.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    database = partial / "colmap.db"
    colmap.fresh_copy(raw, database)
    baselines.colmap_verification(database, options.geometry, options.num_threads)
    mapping = ReconstructOptions(mapper="incremental", num_threads=options.num_threads)
    report = reconstruct(database, scene.image_dir, partial / "models", mapping, progress=False)
    largest = max(report.models, key=lambda model: model.registered_images)
    Path(largest.path).replace(scene.gt_path)
    shutil.rmtree(partial)


def overlapping_pairs(gt: ev.GroundTruth) -> frozenset[tuple[str, str]]:
    """Image-name pairs (sorted) whose views share at least ``min_overlap`` 3D points."""
    min_overlap = ev.EvaluateOptions().min_overlap
    return frozenset(
        (a, b)
        for a, b in combinations(sorted(gt.views), 2)
        if (gt.shared_points(a, b) or 0) >= min_overlap
    )


@dataclass(frozen=True)
class PairCounts:
    """Verified pairs of one database, by label.

    Attributes:
        verified: pairs with a verified geometry.
        wrong: verified pairs that are wrong (see the module docstring).
        true_kept: verified pairs that are true and not wrong.
    """

    verified: int
    wrong: int
    true_kept: int


def count_labelled(
    verified: Iterable[tuple[str, str]], is_true: Callable[[str, str], bool]
) -> PairCounts:
    """Counts from labels alone: a verified pair is wrong where ``is_true`` says it is not."""
    labels = [is_true(a, b) for a, b in verified]
    return PairCounts(len(labels), labels.count(False), labels.count(True))


def count_predictions(
    predictions: Iterable[ev.PairPrediction],
    is_true: Callable[[str, str], bool],
    bad_precision: float = ev.EvaluateOptions().bad_precision,
    overlap_required: bool = False,
) -> PairCounts:
    """Counts against the ground truth: a verified pair is wrong when its inlier precision is
    below ``bad_precision`` (evaluate's bad pairs) or, with ``overlap_required`` (rendered
    scenes, whose ``is_true`` is exact covisibility), when it is not ``is_true``; a true pair
    is kept when verified, not wrong and ``is_true``."""
    verified = [p for p in predictions if p.verified]
    wrong = sum(is_wrong(p, is_true, bad_precision, overlap_required) for p in verified)
    kept = sum(is_true_kept(p, is_true, bad_precision) for p in verified)
    return PairCounts(len(verified), wrong, kept)


def is_wrong(
    prediction: ev.PairPrediction,
    is_true: Callable[[str, str], bool],
    bad_precision: float,
    overlap_required: bool,
) -> bool:
    """Whether a verified pair counts as wrong (:func:`count_predictions`)."""
    not_overlapping = overlap_required and not is_true(prediction.image1, prediction.image2)
    return prediction.precision < bad_precision or not_overlapping


def is_true_kept(
    prediction: ev.PairPrediction, is_true: Callable[[str, str], bool], bad_precision: float
) -> bool:
    """Whether a verified pair counts as a true pair kept: ``is_true`` and not wrong."""
    not_wrong = prediction.precision >= bad_precision
    return not_wrong and is_true(prediction.image1, prediction.image2)


def judge_collection(
    database: Path, raw: Path, scene: BenchScene, gt: ev.GroundTruth | None
) -> list[tuple[str, str, bool, bool]]:
    """(name1, name2, wrong, true kept) of the verified pairs of a collection: a pair across
    two of its scenes is wrong; a pair within one is judged as that scene is, by evaluate's
    bad-pair rule (:func:`is_wrong`, with overlap required in a rendered scene; evaluate leaves
    out the images a pseudo scene's model did not register) or by its labels
    (:func:`count_labelled`)."""
    predictions = {}
    if gt is not None:
        for p in ev.evaluate_database(database, gt, raw_path=raw).predictions:
            predictions[p.image1, p.image2] = predictions[p.image2, p.image1] = p
    bad_precision = ev.EvaluateOptions().bad_precision
    judged = []
    for name1, name2 in verified_pair_names(database):
        member1, member2 = scene.member_of(name1)[0], scene.member_of(name2)[0]
        if member1 is not member2 or member1.gt_path is None:
            true = scene.is_true_pair(name1, name2)
            judged.append((name1, name2, not true, true))
        elif (prediction := predictions.get((name1, name2))) is not None:
            rendered = member1.kind == "rendered"
            wrong = is_wrong(prediction, scene.is_true_pair, bad_precision, rendered)
            kept = is_true_kept(prediction, scene.is_true_pair, bad_precision)
            judged.append((name1, name2, wrong, kept))
    return judged


def verified_pair_names(database: Path) -> list[tuple[str, str]]:
    """The image-name pairs with a verified geometry (read-only)."""
    import pycolmap

    with colmap.open_read_only(database) as reader:
        names = {image_id: name for image_id, (name, _) in reader.images().items()}
        pair_ids = sorted(reader.inlier_matches())
    pairs = [pycolmap.pair_id_to_image_pair(pair_id) for pair_id in pair_ids]
    return [(names[id1], names[id2]) for id1, id2 in pairs]


# --------------------------------------------------------------------------- results


# What a mapping depends on besides its mapper, seed and threads: reconstruct's other
# options. A cached mapping made under other ones is made again (:func:`map_missing`).
MAPPING_SETTINGS = json.dumps(
    {
        key: value
        for key, value in asdict(ReconstructOptions()).items()
        if key not in ("mapper", "num_threads", "random_seed")
    },
    sort_keys=True,
)


@dataclass(frozen=True)
class MappingResult:
    """One mapper on one verified database.

    Attributes:
        mapper: incremental or global.
        images: images in the database.
        registered: registered images of the largest model (0: no model).
        centre_error_median, centre_error_max: ground-truth units after Sim(3) alignment;
            None without ground truth or a model.
        seconds: mapping wall time.
        failure: why there is no model ("" when there is one).
        seed: the mapper's random seed.
        settings: :data:`MAPPING_SETTINGS` when it was made ("": a cache from before they
            were recorded).
    """

    mapper: str
    images: int
    registered: int = 0
    centre_error_median: float | None = None
    centre_error_max: float | None = None
    seconds: float = 0.0
    failure: str = ""
    seed: int = 0
    settings: str = MAPPING_SETTINGS


@dataclass(frozen=True)
class MethodResult:
    """One (scene, matching, method) of the benchmark.

    Attributes:
        counts: verified / wrong / true kept pairs.
        auc5: pose AUC@5 in percent; None without ground truth.
        verify_seconds: verification wall time (the graph stage included).
        graph_seconds: the graph stage's time; None for methods without it.
        graph_rejected: pairs the graph stage rejected; None for methods without it.
        graph_reverified: pairs the graph stage rejected and then re-verified with the
            matches that agree with the graph (kept with a new geometry); None likewise.
        graph_recovered: pairs pairwise verification rejected and the graph stage verified
            with the matches that agree with the graph; None likewise.
        graph_disputed: pairs two near-equal explanations of the graph decided differently
            (``GraphDecision.disputed``); None likewise, and in results cached before.
        mappings: one per mapper.
        key: :func:`cache_key` of the settings it was made with.
    """

    scene: str
    kind: str
    matching: str
    method: str
    counts: PairCounts
    auc5: float | None
    verify_seconds: float
    graph_seconds: float | None
    graph_rejected: int | None
    mappings: tuple[MappingResult, ...]
    key: str = ""
    graph_reverified: int | None = None
    graph_recovered: int | None = None
    graph_disputed: int | None = None

    def to_dict(self) -> dict:
        return ev.to_json(asdict(self))

    @classmethod
    def from_dict(cls, data: dict) -> MethodResult:
        # to_json writes infinite centre errors (under 3 aligned images) as null: None here.
        mappings = tuple(MappingResult(**{"settings": "", **m}) for m in data["mappings"])
        return cls(**{**data, "counts": PairCounts(**data["counts"]), "mappings": mappings})

    def mappings_of(self, mapper: str) -> list[MappingResult]:
        """Every seed's mapping of ``mapper``."""
        return [m for m in self.mappings if m.mapper == mapper]

    def mapping(self, mapper: str, seed: int) -> MappingResult | None:
        return next((m for m in self.mappings if (m.mapper, m.seed) == (mapper, seed)), None)


# --------------------------------------------------------------------------- the run


@dataclass(frozen=True)
class BenchOptions:
    """Settings of one benchmark run.

    Attributes:
        work: raw-database cache, verified copies, models and per-result caches.
        weights: SC-Net weights (None: the shipped ones).
        device: SC-Net device.
        num_threads: threads of pycolmap and OpenCV.
        geometry: estimation options of every method (fixed RANSAC seed).
        graph: the view-graph stage's options.
        matchings: raw-match variants, of :data:`MATCHINGS`.
        methods: methods, of :data:`METHODS`.
        mappers: mappers, of ``reconstruct.MAPPERS``.
        mapping_seeds: random seeds each mapper runs with, each on the same database.
    """

    work: Path
    weights: Path | None = None
    device: str = "auto"
    num_threads: int = 2
    geometry: GeometryOptions = field(default_factory=GeometryOptions)
    graph: GraphOptions = field(default_factory=GraphOptions)
    matchings: tuple[str, ...] = MATCHINGS
    methods: tuple[str, ...] = METHODS
    mappers: tuple[str, ...] = MAPPERS
    mapping_seeds: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self) -> None:
        if not self.mapping_seeds or len(set(self.mapping_seeds)) != len(self.mapping_seeds):
            raise ConfigError(
                f"mapping seeds must be distinct and at least one: {self.mapping_seeds}"
            )
        for name, chosen, known in (
            ("matching", self.matchings, MATCHINGS),
            ("method", self.methods, METHODS),
            ("mapper", self.mappers, MAPPERS),
        ):
            unknown = [value for value in chosen if value not in known]
            if unknown:
                raise ConfigError(f"unknown {name} {unknown}; known: {list(known)}")


def _source_hash(module) -> str:
    return hashlib.sha1(Path(module.__file__).read_bytes()).hexdigest()[:12]


# The graph stage as this process imported it: a result of a graph method made by other code
# of the stage is stale (the stage is under development; a long run must not mix versions).
GRAPH_SOURCE = "+".join(_source_hash(m) for m in (graph_module, verify_package))
# Likewise the pairwise decision of the scnet methods (a cached pairwise result outlived a
# change of how pairs are scored once).
# (verify/__init__ exports functions named like its decide and predict modules, hence
# import_module.)
PAIRWISE_SOURCE = "+".join(
    _source_hash(importlib.import_module(f"scnet_sfm.{name}"))
    for name in ("verify", "verify.decide", "verify.predict", "two_view")
)


def cache_key(options: BenchOptions, method: str = "colmap") -> str:
    """What a cached result depends on apart from its scene, matching and method: the
    weights, the RANSAC seed, for scnet-sfm's methods the pairwise decision's source, and
    for the graph methods the stage's options and source."""
    weights = options.weights.name if options.weights else "shipped"
    key = f"weights={weights} seed={options.geometry.random_seed}"
    if method.startswith("scnet"):
        key += f" pairwise={PAIRWISE_SOURCE}"
    if method.endswith("+graph"):
        key += f" graph={options.graph!r} source={GRAPH_SOURCE}"
    return key


def raw_databases(scene: BenchScene, options: BenchOptions) -> dict[str, Path]:
    """The cached raw-match database of each matching variant, built when missing."""
    cache = options.work / "raw" / scene.name
    cache.mkdir(parents=True, exist_ok=True)
    features = baselines.build_once(
        cache / "features.db",
        lambda p: extract_features(p, scene.image_dir, scene.extraction, progress=False),
    )
    threads = options.num_threads
    variants = {
        "ratio": MatchingOptions(device="cpu", num_threads=threads),
        "mnn": MatchingOptions(mutual_nn=True, device="cpu", num_threads=threads),
    }
    return {
        variant: baselines.build_once(
            cache / f"{variant}.db",
            lambda p, m=variants[variant]: baselines.matched_copy(features, p, m),
        )
        for variant in options.matchings
    }


def verify_method(method: str, database: Path, options: BenchOptions):
    """Verify ``database`` in place with ``method``; returns the graph stage's report (None
    for methods without it)."""
    run = VerifyRun(
        device=options.device, num_threads=options.num_threads, backup=False, progress=False
    )
    if method in ("colmap", "colmap+graph", "oracle"):
        baselines.colmap_verification(database, options.geometry, options.num_threads)
        if method == "colmap+graph":
            return verify_view_graph(database, options.graph, run)
        return None
    verify = VerifyOptions(
        weights=options.weights,
        geometry=options.geometry,
        use_graph=method == "scnet+graph",
        graph=options.graph,
    )
    report = verify_database(database, verify, run)
    return report if verify.use_graph else None


def map_database(
    database: Path,
    scene: BenchScene,
    mapper: str,
    gt: ev.GroundTruth | None,
    threads: int,
    seed: int = 0,
) -> MappingResult:
    """The largest model of one mapper with one random seed, scored against ``gt`` where there
    is one; a database that cannot be mapped gets the reason instead (the benchmark goes on)."""
    with colmap.open_read_only(database) as reader:
        images = len(reader.images())
    output = database.with_name(f"{database.stem}-{mapper}-{seed}")
    start = time.perf_counter()
    options = ReconstructOptions(mapper=mapper, num_threads=threads, random_seed=seed)
    try:
        mapped = baselines.map_largest(database, scene.image_dir, output, options)
    except (ScnetError, RuntimeError, ValueError) as error:  # pycolmap raises RuntimeError
        return MappingResult(
            mapper,
            images,
            seconds=time.perf_counter() - start,
            failure=f"{type(error).__name__}: {error}",
            seed=seed,
        )
    if mapped.reconstruction is None:
        return MappingResult(
            mapper, images, seconds=mapped.seconds, failure=mapped.reason, seed=seed
        )
    registered = mapped.reconstruction.num_reg_images()
    if gt is None:
        return MappingResult(mapper, images, registered, seconds=mapped.seconds, seed=seed)
    median, high = centre_errors(mapped.reconstruction, gt)
    return MappingResult(mapper, images, registered, median, high, mapped.seconds, seed=seed)


def map_missing(
    result: MethodResult, scene: BenchScene, options: BenchOptions, gt: ev.GroundTruth | None
) -> MethodResult:
    """``result`` with a mapping for every mapper and seed of ``options``: those it lacks, or
    has under other :data:`MAPPING_SETTINGS`, are mapped from its verified database."""
    database = run_database(options.work, result.scene, result.matching, result.method)
    current = tuple(m for m in result.mappings if m.settings == MAPPING_SETTINGS)
    mapped = tuple(
        map_database(database, scene, mapper, gt, options.num_threads, seed)
        for mapper, seed in _missing_mappings(result, options)
    )
    if not mapped and len(current) == len(result.mappings):
        return result
    return replace(result, mappings=current + mapped)


def _missing_mappings(result: MethodResult, options: BenchOptions) -> list[tuple[str, int]]:
    """The (mapper, seed) that ``options`` asks for and ``result`` lacks or has under other
    :data:`MAPPING_SETTINGS`; none for a collection, whose models would be of several
    unrelated places."""
    if result.kind == "collection":
        return []
    missing = []
    for mapper in options.mappers:
        for seed in options.mapping_seeds:
            mapping = result.mapping(mapper, seed)
            if mapping is None or mapping.settings != MAPPING_SETTINGS:
                missing.append((mapper, seed))
    return missing


def keep_true_pairs(database: Path, raw: Path, scene: BenchScene, gt: ev.GroundTruth | None) -> int:
    """Reject, in place, every verified pair that the benchmark does not count as a true pair
    kept (:func:`count_predictions` with ground truth, else :func:`count_labelled`): the
    oracle database; in a collection, :func:`judge_collection`'s. Returns how many pairs
    lost their geometry."""
    if scene.kind == "collection":
        judged = judge_collection(database, raw, scene, gt)
        wrong = [(name1, name2) for name1, name2, _, kept in judged if not kept]
    elif gt is None:
        names = verified_pair_names(database)
        wrong = [(a, b) for a, b in names if not scene.is_true_pair(a, b)]
    else:
        bad_precision = ev.EvaluateOptions().bad_precision
        predictions = ev.evaluate_database(database, gt, raw_path=raw).predictions
        wrong = [
            (p.image1, p.image2)
            for p in predictions
            if p.verified and not is_true_kept(p, scene.is_true_pair, bad_precision)
        ]
    with colmap.ColmapDatabase(database) as db:
        ids = {image.name: image_id for image_id, image in db.images().items()}
        db.write_geometries([(*sorted((ids[a], ids[b])), None) for a, b in wrong])
    return len(wrong)


def centre_errors(reconstruction, gt: ev.GroundTruth) -> tuple[float, float]:
    """Median and max camera-centre error after a Sim(3) alignment
    (``evaluate_reconstruction``); inf with fewer than 3 aligned images."""
    scores = ev.evaluate_reconstruction(reconstruction, gt)
    return scores.centre_error_median, scores.centre_error_max


def run_method(
    scene: BenchScene,
    matching: str,
    raw: Path,
    method: str,
    options: BenchOptions,
    gt: ev.GroundTruth | None,
) -> MethodResult:
    """One method on a fresh copy of one raw database: verify, count, evaluate; the mappings
    are :func:`map_missing`'s."""
    database = run_database(options.work, scene.name, matching, method)
    database.parent.mkdir(parents=True, exist_ok=True)
    colmap.fresh_copy(raw, database)
    start = time.perf_counter()
    report = verify_method(method, database, options)
    verify_seconds = time.perf_counter() - start
    if method == "oracle":
        keep_true_pairs(database, raw, scene, gt)
    auc5 = None
    if scene.kind == "collection":
        judged = judge_collection(database, raw, scene, gt)
        wrong = sum(pair_wrong for _, _, pair_wrong, _ in judged)
        counts = PairCounts(len(judged), wrong, sum(kept for *_, kept in judged))
    elif gt is None:
        counts = count_labelled(verified_pair_names(database), scene.is_true_pair)
    else:
        evaluation = ev.evaluate_database(database, gt, raw_path=raw)
        rendered = scene.kind == "rendered"
        counts = count_predictions(
            evaluation.predictions, scene.is_true_pair, overlap_required=rendered
        )
        auc5 = evaluation.pairs.auc[5.0]
    return MethodResult(
        scene.name,
        scene.kind,
        matching,
        method,
        counts,
        auc5,
        verify_seconds,
        None if report is None else report.graph_seconds,
        None if report is None else report.graph_rejected,
        (),
        cache_key(options, method),
        None if report is None else report.graph_reverified,
        None if report is None else report.graph_recovered,
        None if report is None else report.graph_disputed,
    )


def run_database(work: Path, scene: str, matching: str, method: str) -> Path:
    """Where a method's verified copy of a raw database lives."""
    return work / "runs" / scene / matching / f"{method}.db"


def result_path(work: Path, scene: str, matching: str, method: str) -> Path:
    return work / "results" / scene / matching / f"{method}.json"


def read_cached(path: Path, key: str | None) -> MethodResult | None:
    """A cached result made with the same settings (``key``; None: any), else None."""
    try:
        result = MethodResult.from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return result if key is None or result.key == key else None


def graph_sources(results: Sequence[MethodResult]) -> list[str]:
    """The graph-stage sources (:data:`GRAPH_SOURCE`) the graph methods' results were made
    with: one, unless a report shows results of several runs."""
    return sorted({r.key.split("source=")[1] for r in results if "source=" in r.key})


def write_cached(path: Path, result: MethodResult) -> None:
    """Write whole or not at all (a temporary file, then a rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f"{path.name}.partial")
    partial.write_text(json.dumps(result.to_dict(), indent=1))
    partial.replace(path)


def run_scene(
    scene: BenchScene,
    options: BenchOptions,
    log: Callable[[str], None] = lambda _: None,
    run: Callable[..., MethodResult] = run_method,
    compute: bool = True,
) -> list[MethodResult]:
    """Every matching and method on one scene, each result from its cache where it has one;
    without ``compute``, only the cached results, whatever settings made them (what a report
    of a stopped run shows; :func:`graph_sources` says which stage made them)."""
    gt = scene_ground_truth(scene)
    results = []
    databases = None
    for matching in options.matchings:
        for method in options.methods:
            path = result_path(options.work, scene.name, matching, method)
            result = read_cached(path, cache_key(options, method) if compute else None)
            if result is None and not compute:
                log(f"{scene.name} {matching} {method}: not run yet")
                continue
            if compute and result is not None and not _mappable(result, options):
                result = None  # its verified database is gone: verify again
            computed = result is None
            if computed:
                databases = databases or raw_databases(scene, options)
                result = run(scene, matching, databases[matching], method, options, gt)
                write_cached(path, result)  # a kill while mapping keeps the verification
            if compute:
                mapped = map_missing(result, scene, options, gt)
                if mapped is not result:
                    result, computed = mapped, True
                    write_cached(path, result)
            log(f"{scene.name} {matching} {method}: {short(result) if computed else 'cached'}")
            results.append(result)
    return results


def _mappable(result: MethodResult, options: BenchOptions) -> bool:
    """Whether every mapping ``options`` asks for is in ``result`` or can be made from its
    verified database."""
    database = run_database(options.work, result.scene, result.matching, result.method)
    return not _missing_mappings(result, options) or database.is_file()


def run_benchmark(
    scenes: Sequence[BenchScene],
    options: BenchOptions,
    log: Callable[[str], None] = lambda _: None,
    compute: bool = True,
) -> list[MethodResult]:
    """Every scene in turn (:func:`run_scene`); ``<work>/results.json`` holds all results."""
    names = [scene.name for scene in scenes]
    if len(set(names)) != len(names):
        raise ConfigError(f"scene names must be unique, got {names}")
    results = []
    for scene in scenes:
        results += run_scene(scene, options, log, compute=compute)
        write_results(options.work / "results.json", results)
    return results


def write_results(path: Path, results: Sequence[MethodResult]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([r.to_dict() for r in results], indent=1))


# --------------------------------------------------------------------------- the table


def short(result: MethodResult) -> str:
    c = result.counts
    mappers = dict.fromkeys(m.mapper for m in result.mappings)
    maps = ", ".join(f"{m} {_registered(result.mappings_of(m))}" for m in mappers)
    return f"{c.verified} verified, {c.wrong} wrong, {c.true_kept} true; {maps}"


def _share(value: int, reference: int | None) -> str:
    if reference is None:
        return str(value)
    percent = f" ({100 * value / reference:.0f} %)" if reference else ""
    return f"{value} / {reference}{percent}"


def _registered(mappings: Sequence[MappingResult]) -> str:
    """Registered images over the seeds: "10/10", or the range "8-10/10" (a failure is 0)."""
    if not mappings:
        return "-"
    if all(m.failure for m in mappings):
        return "failed"
    counts = [0 if m.failure else m.registered for m in mappings]
    low, high = min(counts), max(counts)
    return f"{low}/{mappings[0].images}" if low == high else f"{low}-{high}/{mappings[0].images}"


def _errors(mappings: Sequence[MappingResult]) -> str:
    """Median over the seeds of each model's median centre error / the largest error of any."""
    scored = [m for m in mappings if not m.failure and m.centre_error_median is not None]
    if not scored:
        return "-"
    median = float(np.median([m.centre_error_median for m in scored]))
    highs = [m.centre_error_max for m in scored]
    high = "inf" if None in highs else f"{max(highs):.3g}"
    return f"{median:.3g} / {high}"


TABLE_COLUMNS = (
    "scene",
    "matching",
    "method",
    "verified",
    "wrong / COLMAP's",
    "true kept / COLMAP's",
    "AUC@5",
    "graph cut (re-verified) + recovered",
    "graph disputed",
    "graph s",
    "verify s",
    "incr. reg",
    "incr. err med / max",
    "global reg",
    "global err med / max",
)


def _graph_changes(r: MethodResult) -> str:
    """``cut (re-verified) + recovered``; results cached before recovery existed show none."""
    return f"{r.graph_rejected} ({r.graph_reverified}) + {r.graph_recovered or 0}"


def results_table(results: Sequence[MethodResult]) -> str:
    """One markdown table; wrong and true pairs against COLMAP's on the same raw database."""
    colmap_counts = {(r.scene, r.matching): r.counts for r in results if r.method == "colmap"}
    lines = ["| " + " | ".join(TABLE_COLUMNS) + " |", "|" + "---|" * len(TABLE_COLUMNS)]
    for r in results:
        reference = colmap_counts.get((r.scene, r.matching))
        incremental, global_ = r.mappings_of("incremental"), r.mappings_of("global")
        cells = [
            r.scene,
            r.matching,
            r.method,
            str(r.counts.verified),
            _share(r.counts.wrong, reference and reference.wrong),
            _share(r.counts.true_kept, reference and reference.true_kept),
            "-" if r.auc5 is None else f"{r.auc5:.1f}",
            "-" if r.graph_rejected is None else _graph_changes(r),
            "-" if r.graph_disputed is None else str(r.graph_disputed),
            "-" if r.graph_seconds is None else f"{r.graph_seconds:.2f}",
            f"{r.verify_seconds:.1f}",
            _registered(incremental),
            _errors(incremental),
            _registered(global_),
            _errors(global_),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def failures(results: Sequence[MethodResult]) -> list[str]:
    """One line per mapper and reason of a method that made no model, with the seeds it
    happened with."""
    lines = []
    for r in results:
        seeds: dict[tuple[str, str], list[int]] = {}
        for m in r.mappings:
            if m.failure:
                seeds.setdefault((m.mapper, m.failure), []).append(m.seed)
        for (mapper, failure), failed in seeds.items():
            listed = ", ".join(map(str, failed))
            lines.append(f"{r.scene} {r.matching} {r.method} {mapper} (seed {listed}): {failure}")
    return lines


__all__ = [
    "GRAPH_SOURCE",
    "KINDS",
    "MAPPING_SETTINGS",
    "MATCHINGS",
    "METHODS",
    "BenchOptions",
    "BenchScene",
    "MappingResult",
    "MethodResult",
    "PairCounts",
    "cache_key",
    "centre_errors",
    "collection_scene",
    "count_labelled",
    "count_predictions",
    "failures",
    "graph_sources",
    "is_true_kept",
    "is_wrong",
    "judge_collection",
    "keep_true_pairs",
    "landmark_of",
    "map_missing",
    "overlapping_pairs",
    "phototourism_scene",
    "pseudo_scene",
    "raw_databases",
    "read_cached",
    "rendered_scene",
    "results_table",
    "run_benchmark",
    "run_database",
    "run_method",
    "run_scene",
    "scene_ground_truth",
    "strecha_scenes",
    "street_scene",
    "verified_pair_names",
    "write_cached",
]

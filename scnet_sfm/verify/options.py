"""Options of ``verify``: the decision rule (presets) apart from the arguments of one run."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from ..device import check_device_name
from ..errors import ConfigError
from ..two_view import GeometryOptions
from .graph import GraphOptions

if TYPE_CHECKING:
    from .shards import Shard

MODES = ("hybrid", "threshold")


@dataclass(frozen=True)
class VerifyOptions:
    """How pairs are decided: the settings a preset (``configs/verify/*.yaml``) names.

    Attributes:
        weights: SC-Net weights file; None uses the weights shipped with the package.
        mode: ``hybrid`` (default; docs/verification.md says why) or ``threshold``.
        logit_threshold: inlier cut of the ``threshold`` mode (paper: 0).
        prune_threshold: keep cut of the ``hybrid`` mode's uniformly sampled model; below 0 so
            that borderline inliers reach the robust estimator, which then decides (the PROSAC
            model uses the network's order instead, no cut).
        geometry: pycolmap estimation options (COLMAP's defaults: 15 inliers, 4 px).
        max_chance_probability: a geometry whose inlier count random matches would reach with
            at least this probability is rejected; 1 turns the test off (COLMAP's behaviour).
            1e-10 per model leaves about 1e-6 after RANSAC's 10,000 hypotheses.
        cascade: decide without the network a pair whose matches are mostly inliers of one
            model, or too few to hold any model of ``geometry.min_num_inliers``
            (:func:`scnet_sfm.verify.decide.decide_without_network`; ``--no-cascade`` sends
            every pair through it). Those pairs take one estimation instead of a forward
            pass and four; docs/performance.md measures both paths on real matches.
        decisive_inlier_ratio: the cascade decides a pair when a probe's fundamental matrix
            explains at least this share of its usable matches.
        probe_max_trials: samples of that probe; 200 draw a clean 7-point sample from 60 %
            inliers with probability 0.997, and a miss only sends the pair to the network.
        use_graph: run the view-graph stage once every pair is decided (``--no-graph`` turns
            it off): it rejects the pairs that the rest of the view graph contradicts.
        graph: the view-graph stage's options.
    """

    weights: Path | None = None
    mode: str = "hybrid"
    logit_threshold: float = 0.0
    prune_threshold: float = -2.0
    geometry: GeometryOptions = field(default_factory=GeometryOptions)
    max_chance_probability: float = 1e-10
    cascade: bool = True
    decisive_inlier_ratio: float = 0.6
    probe_max_trials: int = 200
    use_graph: bool = True
    graph: GraphOptions = field(default_factory=GraphOptions)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not 0 < self.max_chance_probability <= 1:
            raise ConfigError(
                f"max_chance_probability must be in (0, 1], got {self.max_chance_probability}"
            )
        if not 0 < self.decisive_inlier_ratio <= 1:
            raise ConfigError(
                f"decisive_inlier_ratio must be in (0, 1], got {self.decisive_inlier_ratio}"
            )
        if self.probe_max_trials < 1:
            raise ConfigError(f"probe_max_trials must be >= 1, got {self.probe_max_trials}")


@dataclass(frozen=True)
class VerifyRun:
    """How one run goes: where it writes, on what hardware, how it reports. None of it changes
    a pair's decision.

    Attributes:
        device: ``auto`` (CUDA when available), ``cpu`` or ``cuda``, for SC-Net.
        batch_size: pairs per database transaction (each pair is scored alone).
        num_threads: threads for pycolmap's estimation (it releases the GIL); 0 = all cores
            (under torchrun: the cores shared among the host's ranks). With 1 the network and
            the estimation take turns on one core instead of overlapping.
        overwrite: re-verify pairs this tool already verified.
        dry_run: score and estimate but write nothing.
        backup: copy the database to ``<database>.bak`` before changing it in place; an
            earlier run's backup there holds the original and is kept instead.
        output: write into a copy at this path instead of changing the input.
        progress: show a progress bar on stderr.
        shard: verify only this shard of the pairs into its shard folder and leave the
            database unchanged (``--shard i/n``, for schedulers); ``merge_shards`` commits.
        shard_dir: where shard folders go (default ``<database>.scnet-sfm-shards``).
    """

    device: str = "auto"
    batch_size: int = 16
    num_threads: int = 0
    overwrite: bool = False
    dry_run: bool = False
    backup: bool = True
    output: Path | None = None
    progress: bool = True
    shard: Shard | None = None
    shard_dir: Path | None = None

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be at least 1, got {self.batch_size}")
        if self.num_threads < 0:
            raise ConfigError(f"num_threads must be >= 0 (0 = all cores), got {self.num_threads}")
        check_device_name(self.device)

    @property
    def in_place(self) -> bool:
        """Whether the run writes into the input database (not a dry run, no ``output``)."""
        return not self.dry_run and self.output is None

"""The whole chain, ``run(images, workspace)``: extract -> match -> verify -> reconstruct::

    workspace/database.db     SIFT features, raw matches, SC-Net's two-view geometries
    workspace/sparse/<n>/     the sparse models

Every stage resumes, so a re-run does only what is missing:

- extraction runs for the images that have no keypoints in the database;
- matching runs only when some pair that pycolmap's pair generator plans has no matches row
  (pycolmap then matches just those pairs);
- verification skips the pairs its journal records as done (see ``scnet_sfm.verify``);
- mapping is skipped when a model exists, unless ``overwrite`` is set or an earlier stage of
  this run changed the database (the old model would be stale).

Changing camera or matching options does not redo finished stages; start a new workspace for
that.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import ConfigError, WeightsError
from .extract import ExtractionOptions, ExtractionReport, extract_features, list_images
from .match import MatchingOptions, MatchingReport, match_features
from .model.weights import default_weights_path
from .reconstruct import ReconstructOptions, ReconstructReport, reconstruct
from .verify import VerifyOptions, VerifyReport, VerifyRun, verify_database

if TYPE_CHECKING:
    from .viz import Recording

DATABASE_NAME = "database.db"
SPARSE_DIR = "sparse"


@dataclass(frozen=True)
class RunOptions:
    """Options of :func:`run`, one section per stage (``configs/run/*.yaml`` presets).

    Attributes:
        extraction: SIFT extraction and cameras.
        matching: SIFT matching.
        verify: SC-Net verification; ``weights`` None uses the shipped weights.
        reconstruct: mapping.
    """

    extraction: ExtractionOptions = field(default_factory=ExtractionOptions)
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    verify: VerifyOptions = field(default_factory=VerifyOptions)
    reconstruct: ReconstructOptions = field(default_factory=ReconstructOptions)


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


def run(
    image_dir: str | Path,
    workspace: str | Path,
    options: RunOptions | None = None,
    recording: Recording | None = None,
    *,
    verify_run: VerifyRun | None = None,
    rerun_pairs: int = 100,
    overwrite: bool = False,
    progress: bool = True,
) -> RunReport:
    """Extract, match, verify with SC-Net and map the images of ``image_dir`` in ``workspace``.

    See the module docstring for the workspace layout and how stages resume. ``recording``, a
    ``scnet_sfm.viz.Recording``, receives a sample of at most ``rerun_pairs`` of the pairs
    verified now, and the models. ``verify_run`` gives SC-Net's device, batch size and threads;
    the workspace database is verified in place without a backup (raw matches are never
    touched). ``overwrite`` verifies every pair again and maps again.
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
    extraction = extract_features(database, image_dir, options.extraction, progress=progress)
    matching = match_features(database, options.matching, progress=progress)
    verify_run = replace(
        verify_run or VerifyRun(), overwrite=overwrite, backup=False, progress=progress
    )
    if verify_run.dry_run or verify_run.output is not None:
        raise ConfigError("dry_run and output do not apply inside run: it verifies its workspace")
    with pair_logger(recording, database, image_dir, max_pairs=rerun_pairs) as on_pair:
        on_graph = on_pair.graph if on_pair is not None else None
        verification = verify_database(database, options.verify, verify_run, on_pair, on_graph)
    verified_now = verification.pairs_verified + verification.pairs_rejected
    changed = bool(extraction.extracted or matching.matched or verified_now)
    reconstruction = reconstruct(
        database,
        image_dir,
        workspace / SPARSE_DIR,
        options.reconstruct,
        recording,
        overwrite=overwrite or changed,
        progress=progress,
    )
    return RunReport(str(workspace), extraction, matching, verification, reconstruction)

"""The whole chain, ``run(images, workspace)``: extract -> match -> verify -> reconstruct::

    workspace/database.db     SIFT features, raw matches, SC-Net's two-view geometries
    workspace/sparse/<n>/     the sparse models
    workspace/run.json        the settings each stage ran with, and the images' identity

Every stage resumes, so a re-run does only what is missing:

- extraction runs for the images that have no keypoints in the database;
- matching runs only when some pair that pycolmap's pair generator plans has no matches row
  (pycolmap then matches just those pairs);
- verification skips the pairs its journal records as done (see ``scnet_sfm.verify``);
- mapping is skipped when a model exists, unless ``overwrite`` is set or an earlier stage of
  this run changed the database (the old model would be stale).

A re-run never reuses work made with other settings. ``run.json`` records what each stage's
result depends on (its options less device and threads; for extraction also each image's
size and modification time). When a setting or an image changed, ``run`` stops with a
:class:`MappingError` naming it, and with ``overwrite`` it redoes that stage and every stage
after it. Images added to the folder are not a change: extraction and matching resume for them.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from . import colmap
from .colmap.validate import wal_sidecars
from .config import plain
from .errors import ConfigError, MappingError, WeightsError
from .extract import ExtractionOptions, ExtractionReport, extract_features, list_images
from .match import MatchingOptions, MatchingReport, clear_matches, match_features
from .model.weights import default_weights_path
from .reconstruct import (
    ReconstructOptions,
    ReconstructReport,
    model_dirs,
    reconstruct,
    remove_models,
)
from .verify import VerifyOptions, VerifyReport, VerifyRun, verify_database

if TYPE_CHECKING:
    from .viz import Recording

DATABASE_NAME = "database.db"
SPARSE_DIR = "sparse"
SETTINGS_NAME = "run.json"
STAGES = ("extraction", "matching", "verify", "reconstruct")
# Options that say how a stage runs, not what it computes: changing them reuses the work.
_RUN_ONLY_KEYS = ("device", "num_threads")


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
    """The reports of the four stages of :func:`run`; ``redone`` is the first stage redone
    because its settings changed (None when the workspace was new or unchanged)."""

    workspace: str
    extraction: ExtractionReport
    matching: MatchingReport
    verify: VerifyReport
    reconstruct: ReconstructReport
    redone: str | None = None

    def to_dict(self) -> dict:
        return {
            "workspace": self.workspace,
            "redone": self.redone,
            "extraction": asdict(self.extraction),
            "matching": asdict(self.matching),
            "verify": self.verify.to_dict(),
            "reconstruct": self.reconstruct.to_dict(),
        }

    def summary(self) -> str:
        stages = (self.extraction, self.matching)
        redone = [f"settings changed: redid {self.redone} and later stages"] if self.redone else []
        return "\n".join(
            redone
            + [stage.summary() for stage in stages]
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
    touched). ``overwrite`` verifies every pair again and maps again, and redoes extraction or
    matching too when their settings changed.

    Raises:
        MappingError: a setting or an image differs from the workspace's record (without
            ``overwrite``), or a stage cannot run.
    """
    from .viz import pair_logger

    options = options or RunOptions()
    image_dir, workspace = Path(image_dir), Path(workspace)
    if options.verify.weights is None and default_weights_path() is None:
        # Found out before the slow stages rather than after them.
        raise WeightsError("this scnet-sfm build ships no default weights; pass --weights FILE")
    verify_run = replace(
        verify_run or VerifyRun(), overwrite=overwrite, backup=False, progress=progress
    )
    if verify_run.dry_run or verify_run.output is not None:
        raise ConfigError("dry_run and output do not apply inside run: it verifies its workspace")
    # A missing or empty folder fails before the workspace is made.
    settings = workspace_settings(options, image_dir, list_images(image_dir))
    redone = prepare_workspace(workspace, settings, overwrite=overwrite)
    database = workspace / DATABASE_NAME
    extraction = extract_features(database, image_dir, options.extraction, progress=progress)
    matching = match_features(database, options.matching, progress=progress)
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
    return RunReport(str(workspace), extraction, matching, verification, reconstruction, redone)


# --------------------------------------------------------------------------- settings record


def workspace_settings(options: RunOptions, image_dir: Path, names: list[str]) -> dict:
    """What each stage's result depends on, as ``run.json`` holds it (JSON types only)."""
    settings = {stage: plain(getattr(options, stage)) for stage in STAGES}
    for stage in settings.values():
        for key in _RUN_ONLY_KEYS:
            stage.pop(key, None)
    settings["extraction"]["images"] = {name: image_identity(image_dir / name) for name in names}
    return json.loads(json.dumps(settings))  # the types a read-back record has


def image_identity(path: Path) -> list[int]:
    """[size in bytes, modification time in whole seconds]: whole seconds because copies
    that keep times (cp -p, rsync -a) may round them."""
    stat = path.stat()
    return [stat.st_size, int(stat.st_mtime)]


def prepare_workspace(workspace: Path, settings: dict, *, overwrite: bool) -> str | None:
    """Check the workspace against ``settings``; with ``overwrite``, clear the stages whose
    settings changed. Returns the first stage to redo (None: new or unchanged), after
    recording ``settings`` in ``run.json``.

    The stages are cleared before the record is written, so an interrupted run can never
    leave results of old settings under a record of new ones.
    """
    database, record = workspace / DATABASE_NAME, workspace / SETTINGS_NAME
    if record.is_file():
        stage, change = first_change(json.loads(record.read_text()), settings)
    elif database.exists() or model_dirs(workspace / SPARSE_DIR):
        stage, change = STAGES[0], f"it has no {SETTINGS_NAME} record of its settings"
    else:
        stage = change = None
    if stage is not None:
        if not overwrite:
            raise MappingError(
                f"workspace {workspace} was made with other settings: {change}; pass "
                f"--overwrite to redo {stage} and the stages after it, or use a new workspace"
            )
        clear_stages(workspace, stage)
    workspace.mkdir(parents=True, exist_ok=True)
    temporary = record.with_suffix(".tmp")
    temporary.write_text(json.dumps(settings, indent=1))
    os.replace(temporary, record)  # a kill cannot leave a torn record
    return stage


def first_change(recorded: dict, settings: dict) -> tuple[str | None, str | None]:
    """The first stage whose settings differ from the record, and the first difference."""
    for stage in STAGES:
        change = _difference(recorded.get(stage, {}), settings[stage], stage)
        if change is not None:
            return stage, change
    return None, None


def _difference(recorded: dict, current: dict, prefix: str) -> str | None:
    for key in sorted(recorded.keys() | current.keys()):
        if key == "images":
            change = _image_change(recorded.get(key, {}), current[key])
        elif isinstance(current.get(key), dict) and isinstance(recorded.get(key), dict):
            change = _difference(recorded[key], current[key], f"{prefix}.{key}")
        elif recorded.get(key) != current.get(key):
            change = f"{prefix}.{key} was {recorded.get(key)!r}, now {current.get(key)!r}"
        else:
            change = None
        if change is not None:
            return change
    return None


def _image_change(recorded: dict, current: dict) -> str | None:
    # Added images are fine: extraction and matching resume for them.
    for name, identity in sorted(recorded.items()):
        if name not in current:
            return f"image {name} is gone from the image folder"
        if current[name] != identity:
            return f"image {name} changed (size or modification time)"
    return None


def clear_stages(workspace: Path, stage: str) -> None:
    """Remove what ``stage`` and the stages after it made, so that they run again."""
    database = workspace / DATABASE_NAME
    remove_models(workspace / SPARSE_DIR)
    if stage == "extraction":
        for path in (database, *wal_sidecars(database), colmap.journal_path(database)):
            path.unlink(missing_ok=True)
    elif stage != "reconstruct" and database.exists():
        colmap.reset_journal(database)
        if stage == "matching":
            clear_matches(database)

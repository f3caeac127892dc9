"""SC-Net verification of a COLMAP database: raw matches in, two-view geometries out.

``verify_database(path, VerifyOptions()) -> VerifyReport`` reads every matched pair, scores its
matches with SC-Net in batches, decides the inliers, estimates the geometry with pycolmap and
writes one ``TwoViewGeometry`` per accepted pair (a rejected pair gets none). Raw matches are
never touched. Writes go in one transaction per batch and a sidecar journal records finished
pairs, so an interrupted run leaves a consistent database and a re-run resumes. A run that
writes into the database holds its run lock (:mod:`scnet_sfm.colmap.lock`), and backs it up
to ``<database>.bak`` before its first write unless an earlier run's backup of the original
is there; a run with nothing to do writes nothing, not even a backup.

A pair whose matches are mostly inliers of one model, or too few to hold any model COLMAP
would keep, is decided first, without the network (the cascade,
:func:`scnet_sfm.verify.decide.decide_without_network`; ``cascade=False`` turns it off); the
network scores the others.

Inlier modes:
- ``threshold``: the paper's rule, logit > ``logit_threshold``; pycolmap then estimates E / F / H
  and the configuration on those inliers only.
- ``hybrid``: two fundamental matrices found by OpenCV's USAC with SC-Net's guidance, from
  uniform samples of the matches it keeps (logit > ``prune_threshold``, a looser cut) and by
  PROSAC over all matches in its order; pycolmap estimates the geometry on the raw matches near
  the one that explains more of them (where that estimate loses the model, pycolmap's own
  RANSAC on the cut is tried too), so the final inliers agree with one geometric model.

In both modes a geometry is kept only if chance could not have produced it: random matches would
reach its inlier count with probability below ``max_chance_probability`` (see
:func:`scnet_sfm.two_view.chance_log10_probability`). COLMAP's own floor is a fixed 15 inliers,
which hundreds of mutual-nearest-neighbour matches between unrelated images pass.

Once every pair is decided (after a resumed run too), the view-graph stage
(:mod:`scnet_sfm.verify.graph`) looks at the verified pairs together and rejects those whose
relative rotation the rest of the graph contradicts: repeated facades and other doppelgangers
that every pairwise test accepts. Its removals are written and journaled like any rejection.

Past one process (:mod:`scnet_sfm.verify.shards`): under ``torchrun`` every rank verifies its
own shard of the pairs into a shard file, reading the database read-only, and rank 0 commits
them all once every rank is done; ``VerifyRun.shard`` (``--shard i/n``) does one shard for a
scheduler's job, and ``merge_shards`` (``--merge``) commits shard files written elsewhere. The
pairs are decided by the same code in every case (``run_batches``); only where a batch's
verdicts go differs.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pycolmap
from threadpoolctl import threadpool_limits

from .. import colmap
from ..colmap import ColmapDatabase
from ..device import resolve_device
from ..errors import ConfigError, DatabaseError
from ..inputs import MIN_CORRESPONDENCES, PairInput, PairReader, batches, lookahead
from ..stages import quiet_colmap
from . import distributed
from .decide import decide, decide_without_network, has_scores
from .graph import (
    GraphDecision,
    GraphOptions,
    keep_agreeing_pairs,
    read_view_graph,
    recover_unverified,
    reject_inconsistent_pairs,
    reverify_rejected,
    with_recovered,
)
from .options import MODES, VerifyOptions, VerifyRun
from .predict import load_model, one_cpu_thread, predict_logits, score_pair
from .shards import (
    DecidedPair,
    Shard,
    ShardWriter,
    default_shard_dir,
    finished_pair_ids,
    iter_batches,
    remove_shard_dir,
    settings_of,
)

PairCallback = Callable[[PairInput, "np.ndarray | None", "pycolmap.TwoViewGeometry | None"], None]
GraphCallback = Callable[[GraphDecision], None]

__all__ = [
    "MODES",
    "GraphCallback",
    "PairCallback",
    "Shard",
    "VerifyOptions",
    "VerifyReport",
    "VerifyRun",
    "merge_shards",
    "verify_database",
    "verify_view_graph",
]


@dataclass
class VerifyReport:
    """What a run did; ``to_dict`` gives the ``--json`` summary."""

    database: str
    pairs_total: int = 0
    pairs_skipped: int = 0
    pairs_verified: int = 0
    pairs_rejected: int = 0
    pairs_unscored: int = 0
    pairs_decisive: int = 0
    inliers: int = 0
    matches: int = 0
    seconds: float = 0.0
    dry_run: bool = False
    backup: str | None = None
    backup_made: bool = False
    mode: str = "hybrid"
    device: str = "cpu"
    graph_pairs: int = 0
    graph_rejected: int = 0
    graph_reverified: int = 0
    graph_recovered: int = 0
    graph_disputed: int = 0
    graph_disputed_images: list[str] = field(default_factory=list)
    graph_seconds: float = 0.0
    # Choosing the device and loading the weights: start-up, which a throughput leaves out.
    network_seconds: float = 0.0
    shard: str | None = None
    pairs_pending: int = 0
    shard_stale: int = 0

    @property
    def pairs_per_second(self) -> float:
        processed = self.pairs_verified + self.pairs_rejected
        return processed / self.seconds if self.seconds > 0 else 0.0

    def to_dict(self) -> dict:
        return {**asdict(self), "pairs_per_second": round(self.pairs_per_second, 3)}

    def summary(self) -> str:
        return (
            f"{counted(self.pairs_verified, 'pair')} verified, {self.pairs_rejected} rejected, "
            f"{self.pairs_skipped} skipped (already verified) of {self.pairs_total}; "
            f"{counted(self.inliers, 'inlier')} of {counted(self.matches, 'match')}; "
            f"{self.seconds:.1f} s, {self.pairs_per_second:.1f} pairs/s"
            + (
                f"; {self.pairs_decisive} decided without the network (one model explains "
                "most of their matches, or too few matches for any)"
                if self.pairs_decisive
                else ""
            )
            + (
                f"; {counted(self.pairs_unscored, 'pair')} with non-finite network scores "
                "decided by COLMAP's plain estimation"
                if self.pairs_unscored
                else ""
            )
            + (
                f"; the view graph rejected {self.graph_rejected} of "
                f"{counted(self.graph_pairs, 'verified pair')}, re-verified "
                f"{self.graph_reverified} and recovered {self.graph_recovered} that pairwise "
                f"verification rejected ({self.graph_seconds:.1f} s)"
                if self.graph_pairs
                else ""
            )
            + (
                f"; {counted(self.graph_disputed, 'pair')} among "
                f"{counted(len(self.graph_disputed_images), 'image')} decided on a near tie "
                "between two explanations of the view graph (symmetric or repeated structure): "
                "check the poses of those images (--json lists them)"
                if self.graph_disputed
                else ""
            )
            + (
                f"; backup {self.backup} "
                f"({'made now' if self.backup_made else 'of the original, kept from before'})"
                if self.backup
                else ""
            )
            + (
                f"; shard {self.shard}: verdicts kept in shard files until a merge"
                if self.shard
                else ""
            )
            + (
                f"; {counted(self.shard_stale, 'shard verdict')} dropped: the raw matches "
                "changed since"
                if self.shard_stale
                else ""
            )
            + (
                f"; {counted(self.pairs_pending, 'pair')} without a verdict yet (run their "
                "shards, then merge again; the view-graph stage waits for them)"
                if self.pairs_pending
                else ""
            )
            + (" (dry run: nothing written)" if self.dry_run else "")
        )


def counted(count: int, noun: str) -> str:
    """``1 pair``, ``2 pairs``, ``1 match``, ``2 matches``."""
    if count == 1:
        return f"{count} {noun}"
    return f"{count} {noun}{'es' if noun.endswith('ch') else 's'}"


@dataclass(frozen=True)
class Target:
    """The database a run works on, and the backup of the input, if any."""

    path: Path
    backup: Path | None = None
    backup_made: bool = False


@contextlib.contextmanager
def open_target(path: Path, run: VerifyRun, writes: bool) -> Iterator[Target]:
    """The database to work on: the input (backed up unless nothing will be written), an
    ``--output`` copy, or a dry run's scratch copy.

    pycolmap writes the file header whenever it opens a database, so a dry run works on a
    scratch copy.
    """
    if run.dry_run:
        with tempfile.TemporaryDirectory(prefix="scnet-sfm-") as scratch:
            target = Path(scratch) / path.name
            colmap.copy_database(path, target)
            yield Target(target)
    elif run.output is not None:
        if run.output.exists():
            raise DatabaseError(f"--output {run.output} exists; choose a new path")
        colmap.copy_database(path, run.output)
        yield Target(run.output)
    elif run.backup and writes:
        yield Target(path, *colmap.backup_database(path))
    else:
        yield Target(path)


@contextlib.contextmanager
def start_run(path: Path, run: VerifyRun) -> Iterator[None]:
    """Check the database for this run. A run that writes into it holds its run lock, taken
    before SQLite's write lock is probed, so that a second run never competes for SQLite's
    lock with the writes of the first. A read-only or locked database serves a dry run or an
    ``--output`` copy: they only read it."""
    colmap.check_database(path, writable=False)
    if not run.in_place:
        yield
        return
    colmap.check_writable(path)
    with colmap.exclusive_run(path):
        colmap.check_write_lock_free(path)
        yield


def pending_pair_ids(path: Path, overwrite: bool) -> tuple[list[int], list[int]]:
    """(every pair with raw matches, those to verify now), read without changing the file so
    that a run with nothing to do neither backs up nor opens it with pycolmap."""
    with colmap.open_read_only(path) as reader:
        num_matches, num_inliers = reader.num_matches(), reader.num_inliers()
    pair_ids = sorted(num_matches)
    done = set() if overwrite else colmap.completed_pair_ids(path, num_matches, num_inliers)
    return pair_ids, [pair_id for pair_id in pair_ids if pair_id not in done]


def check_inputs(path: Path) -> None:
    """What every pair's scoring relies on: finite keypoints and in-range matches."""
    colmap.check_keypoints(path)
    colmap.check_matches(path)


def verify_database(
    path: str | Path,
    options: VerifyOptions | None = None,
    run: VerifyRun | None = None,
    on_pair: PairCallback | None = None,
    on_graph: GraphCallback | None = None,
) -> VerifyReport:
    """Verify every matched pair of a COLMAP database with SC-Net. See the module docstring.

    ``options`` decide the pairs; ``run`` says how this run goes (device, batches, backup,
    dry run, output copy, progress, shard).

    ``on_pair(item, logits, geometry)`` is called for each pair this process decides (logits
    None for a pair the cascade decided without the network) and
    ``on_graph(decision)`` once with the view-graph stage's decision (e.g. to log them to
    rerun). Input a user must fix raises DatabaseError / WeightsError before anything is
    written, and leaves the database byte-identical. Under torchrun every rank returns a
    report: rank 0's covers the whole job, the others' their own shard.
    """
    options = options or VerifyOptions()
    run = run or VerifyRun()
    path = Path(path)
    ranks = distributed.current_ranks()
    if run.shard is not None or ranks.world_size > 1:
        check_splittable(run, ranks)
    if run.shard is not None:
        return verify_shard(path, options, run, on_pair)
    if ranks.world_size > 1:
        return verify_on_ranks(path, options, run, ranks, on_pair, on_graph)
    start = time.perf_counter()
    with start_run(path, run):
        check_inputs(path)
        loading = time.perf_counter()
        device = resolve_device(run.device)
        model = load_model(options.weights, device)
        network_seconds = time.perf_counter() - loading
        pair_ids, todo = pending_pair_ids(path, run.overwrite)
        # The stage runs after any new verdict, and after a run that ended before it did.
        graph_due = options.use_graph and (bool(todo) or not colmap.graph_is_current(path))
        writes = bool(todo) or graph_due
        with open_target(path, run, writes) as target:
            report = target_report(path, target, run, options)
            report.pairs_total, report.pairs_skipped = len(pair_ids), len(pair_ids) - len(todo)
            report.device, report.network_seconds = str(device), network_seconds
            if run.overwrite and not run.dry_run:
                colmap.reset_journal(target.path)
            if writes:
                with ColmapDatabase(target.path) as db:

                    def write(decided: list[DecidedPair]) -> None:
                        # A dry run writes too, into its scratch copy, so the graph stage sees
                        # its pairs.
                        write_journaled(db, [d.item for d in decided])

                    run_batches(db, model, todo, options, run, device, report, on_pair, write)
                    if graph_due:
                        check_view_graph(db, options, run.batch_size, report, on_graph)
    report.seconds = time.perf_counter() - start
    return report


def target_report(path: Path, target: Target, run: VerifyRun, options) -> VerifyReport:
    """A report of a run that writes into ``target``."""
    return VerifyReport(
        database=str(path if run.dry_run else target.path),
        dry_run=run.dry_run,
        backup=target.backup and str(target.backup),
        backup_made=target.backup_made,
        mode=options.mode,
    )


def check_splittable(run: VerifyRun, ranks: distributed.Ranks) -> None:
    """ConfigError for the run settings a split run cannot honour."""
    if run.dry_run:
        raise ConfigError("a dry run cannot be split: run it without torchrun or --shard")
    if run.shard is not None and ranks.world_size > 1:
        raise ConfigError("under torchrun the ranks are the shards: leave out --shard")
    if run.shard is not None and run.output is not None:
        raise ConfigError("--shard writes shard files only; give --output to --merge")


def shard_dir_of(path: Path, run: VerifyRun) -> Path:
    return run.shard_dir or default_shard_dir(path)


def verify_shard(
    path: Path, options: VerifyOptions, run: VerifyRun, on_pair: PairCallback | None = None
) -> VerifyReport:
    """Verify the pairs of ``run.shard`` into its shard folder; the database is only read.
    The shard's earlier batch files are kept (``--overwrite`` starts the shard over)."""
    colmap.check_database(path, writable=False)
    check_inputs(path)
    device = resolve_device(run.device)
    model = load_model(options.weights, device)
    return compute_shard(path, options, run, run.shard, model, on_pair)


def compute_shard(path, options, run, shard: Shard, model, on_pair=None) -> VerifyReport:
    """Decide the pairs of ``shard`` that have no verdict yet (neither journaled in the
    database nor in a shard file) and write them into the shard's folder."""
    start = time.perf_counter()
    shard_dir = shard_dir_of(path, run)
    folder = shard_dir / shard.name
    shard_dir.mkdir(parents=True, exist_ok=True)
    settings = settings_of(options)
    device = next(model.parameters()).device
    with colmap.exclusive_run(folder):
        if run.overwrite:
            shutil.rmtree(folder, ignore_errors=True)
        _, todo = pending_pair_ids(path, run.overwrite)
        finished = {} if run.overwrite else finished_pair_ids(shard_dir, settings)
        with colmap.open_read_only(path) as reader:
            num_matches = reader.num_matches()
            mine = [p for p in todo if shard.owns(p) and finished.get(p) != num_matches.get(p)]
            report = VerifyReport(
                str(path), pairs_total=len(mine), mode=options.mode, device=str(device)
            )
            report.shard = shard.name
            writer = ShardWriter(folder, settings, len(mine))
            run_batches(reader, model, mine, options, run, device, report, on_pair, writer.write)
    report.seconds = time.perf_counter() - start
    return report


def verify_on_ranks(path, options, run, ranks, on_pair, on_graph) -> VerifyReport:
    """One rank of a torchrun job: verify this rank's shard; rank 0, which holds the run lock
    throughout, then commits every shard and runs the view-graph stage."""
    start = time.perf_counter()
    shard = Shard(ranks.rank, ranks.world_size)
    cores = max(1, (os.cpu_count() or 1) // ranks.local_world_size)
    rank_run = replace(
        run,
        num_threads=run.num_threads or cores,
        overwrite=False,
        progress=run.progress and ranks.is_writer,  # one bar on the terminal, rank 0's
    )
    with distributed.process_group(ranks), contextlib.ExitStack() as lock:

        def prepare():
            if ranks.is_writer:
                lock.enter_context(start_run(path, run))
                check_inputs(path)
                if run.overwrite:
                    colmap.reset_journal(path)
                    shutil.rmtree(shard_dir_of(path, run), ignore_errors=True)
            return load_model(options.weights, resolve_device(run.device, ranks.local_rank))

        model = distributed.all_succeed(prepare, ranks)
        report = compute_shard(path, options, rank_run, shard, model, on_pair)
        distributed.barrier()
        if ranks.is_writer:
            report = commit_shards(path, options, replace(run, overwrite=False), on_graph)
    report.seconds = time.perf_counter() - start
    return report


def merge_shards(
    path: str | Path,
    options: VerifyOptions | None = None,
    run: VerifyRun | None = None,
    on_graph: GraphCallback | None = None,
) -> VerifyReport:
    """Commit the shard files of ``path`` (``--merge``), then run the view-graph stage once
    no pair lacks a verdict. ``options`` must be the shards' (DatabaseError otherwise)."""
    options = options or VerifyOptions()
    run = run or VerifyRun()
    path = Path(path)
    start = time.perf_counter()
    with start_run(path, run):
        report = commit_shards(path, options, run, on_graph)
    report.seconds = time.perf_counter() - start
    return report


def commit_shards(path: Path, options, run: VerifyRun, on_graph=None) -> VerifyReport:
    """The writer: every batch file in one journaled transaction each, skipping pairs already
    done and dropping verdicts whose raw matches changed since; files committed into the
    input are deleted."""
    shard_dir = shard_dir_of(path, run)
    settings = settings_of(options)
    # Read (and their settings checked) before anything opens the database.
    verdicts = finished_pair_ids(shard_dir, settings)
    pair_ids, todo = pending_pair_ids(path, run.overwrite)
    # The stage runs once no pair lacks a verdict, after new ones or an unfinished stage.
    graph_due = (
        options.use_graph
        and not set(todo) - verdicts.keys()
        and (bool(verdicts) or not colmap.graph_is_current(path))
    )
    if not verdicts and not graph_due:  # nothing to write: leave the file untouched
        return VerifyReport(
            str(path),
            pairs_total=len(pair_ids),
            pairs_skipped=len(pair_ids) - len(todo),
            pairs_pending=len(todo),
            mode=options.mode,
        )
    with open_target(path, run, writes=True) as target:
        report = target_report(path, target, run, options)
        if run.overwrite and not run.dry_run:
            colmap.reset_journal(target.path)
        with ColmapDatabase(target.path) as db:
            done, counts = db.completed_pair_ids(), db.num_matches()
            report.pairs_total, report.pairs_skipped = len(counts), len(done)
            for batch_file, decided in iter_batches(shard_dir, settings):
                fresh = [d for d in decided if counts.get(d.pair_id) == d.num_matches]
                report.shard_stale += len(decided) - len(fresh)
                fresh = [d for d in fresh if d.pair_id not in done]
                write_journaled(db, [d.item for d in fresh])
                count_decided(report, fresh)
                done.update(d.pair_id for d in fresh)
                if target.path == path:
                    batch_file.unlink()
            report.pairs_pending = len(counts.keys() - done)
            if graph_due and not report.pairs_pending:
                check_view_graph(db, options, run.batch_size, report, on_graph)
    if target.path == path:
        remove_shard_dir(shard_dir)
    return report


def run_batches(source, model, todo, options, run, device, report, on_pair, write) -> None:
    """Decide the pairs ``todo`` of ``source`` (a ``ColmapDatabase`` or a read-only
    ``DatabaseReader``) and hand each batch's verdicts to ``write`` (a journaled transaction,
    or a shard file).

    Each batch goes through three steps: the cascade's decisions in the thread pool
    (:func:`probe_chunk`), the network on the pairs it left (:func:`submit_chunk`, which
    starts their decisions in the pool) and the verdicts (:func:`finish_chunk`). With more
    than one thread every step works one batch ahead of the next. On a GPU the network scores
    batch k + 1 while the pool estimates batch k and probes batch k + 2; on a CPU the pool's
    threads score pairs too, each pair alone on one torch thread, so the network and the
    estimation of other pairs share every core (once the estimation got cheaper than the
    network, a network confined to the main thread left a core idle). With one thread the
    steps take turns, so that a process given one core (a torchrun rank among as many as there
    are cores) uses one. Each pair's result is the same either way.
    """
    reader = PairReader(source)
    threads = run.num_threads or os.cpu_count() or 1
    ahead = 1 if threads > 1 else 0
    with (
        progress_bar(len(todo), run.progress) as progress,
        ThreadPoolExecutor(threads) as pool,
        one_cpu_thread(device),
    ):
        probed = (
            probe_chunk(pool, reader, list(source.iter_pairs(chunk_ids)), options)
            for chunk_ids in batches(todo, run.batch_size)
        )
        submitted = (
            submit_chunk(pool, model, reader, batch, device, options)
            for batch in lookahead(probed, ahead)
        )
        for batch in lookahead(submitted, ahead):
            finish_chunk(batch, write, report, on_pair, progress)


def finish_chunk(submitted, write, report, on_pair, progress) -> None:
    """Wait for one batch's decisions, write them and count them."""
    decided = collect_chunk(submitted, on_pair)
    write(decided)
    count_decided(report, decided)
    progress.update(len(decided))


def count_decided(report: VerifyReport, decided: Sequence[DecidedPair]) -> None:
    for pair in decided:
        report.matches += pair.num_matches
        report.pairs_unscored += not pair.scored
        report.pairs_decisive += pair.decisive
        if pair.geometry is None:
            report.pairs_rejected += 1
        else:
            report.pairs_verified += 1
            report.inliers += len(pair.geometry.inlier_matches)


def write_journaled(db: ColmapDatabase, items: list) -> None:
    """One transaction, then its journal line: a kill in between only loses the line."""
    colmap.append_journal(db.path, db.write_geometries(items))


def check_view_graph(
    db: ColmapDatabase, options: VerifyOptions, batch_size: int, report, on_graph=None
) -> GraphDecision:
    """Reject the verified pairs the view graph contradicts, one journaled batch at a time; a
    rejected or loose pair whose matches hold a minority that agrees with the graph gets that
    geometry instead (:func:`scnet_sfm.verify.graph.reverify_rejected`), a rejected pair
    whose own inliers fit the graph keeps its geometry
    (:func:`scnet_sfm.verify.graph.keep_agreeing_pairs`), and a pair that pairwise
    verification rejected gets the geometry of its matches that agree with the graph, where
    they pass the pairwise tests (:func:`scnet_sfm.verify.graph.recover_unverified`)."""
    start = time.perf_counter()
    # One thread for NumPy's BLAS and OpenMP here: the stage's products are small, and on a
    # busy machine idle pool threads spinning for work made them several times slower
    # (docs/performance.md).
    with quiet_colmap(), threadpool_limits(1):
        graph = read_view_graph(db, db.verified_pair_ids(), options.graph)
        decision = reject_inconsistent_pairs(graph.pairs, options.graph)
        recovered = reverify_rejected(
            db, graph, decision, options.geometry, options.max_chance_probability
        )
        decision = keep_agreeing_pairs(
            db, graph, decision, options.geometry, options.graph.min_agreeing_share, recovered
        )
        added = recover_unverified(
            db,
            graph,
            decision,
            unverified_pair_ids(db, options.geometry.min_num_inliers),
            options.geometry,
            options.max_chance_probability,
        )
        decision = with_recovered(decision, sorted(added))
    changed = {**recovered, **added}
    items = [
        (*pycolmap.pair_id_to_image_pair(v.pair_id), changed.get(v.pair_id))
        for v in decision.verdicts
        if not v.kept or v.pair_id in changed
    ]
    for chunk in batches(items, batch_size):
        write_journaled(db, chunk)
    colmap.append_graph_done(db.path)
    report.graph_pairs = len(graph.pairs)
    report.graph_rejected = len(decision.rejected_pair_ids - recovered.keys())
    report.graph_reverified = len(recovered)
    report.graph_recovered = len(added)
    report.graph_disputed = len(decision.disputed)
    images = db.images()
    report.graph_disputed_images = sorted(images[i].name for i in decision.disputed_image_ids)
    report.graph_seconds = time.perf_counter() - start
    if on_graph is not None:
        on_graph(decision)
    return decision


def unverified_pair_ids(db: ColmapDatabase, min_matches: int) -> list[int]:
    """Pairs with at least ``min_matches`` raw matches and no verified geometry, ascending."""
    verified = db.verified_pair_ids()
    counts = db.num_matches()
    return sorted(p for p, n in counts.items() if n >= min_matches and p not in verified)


def verify_view_graph(
    path: str | Path,
    options: GraphOptions | None = None,
    run: VerifyRun | None = None,
    on_graph: GraphCallback | None = None,
    *,
    rule: VerifyOptions | None = None,
) -> VerifyReport:
    """The view-graph stage alone, on a database whose pairs are verified already (by
    ``verify_database`` or by COLMAP): the same lock, backup, dry-run and output rules.
    ``rule`` gives the estimation options and chance test that re-verified pairs pass."""
    run = run or VerifyRun()
    rule = replace(rule or VerifyOptions(), graph=options or GraphOptions())
    path = Path(path)
    start = time.perf_counter()
    with start_run(path, run), open_target(path, run, writes=True) as target:
        report = target_report(path, target, run, rule)
        with ColmapDatabase(target.path) as db:
            check_view_graph(db, rule, run.batch_size, report, on_graph)
    report.seconds = time.perf_counter() - start
    return report


def probe_chunk(pool: ThreadPoolExecutor, reader, chunk, options):
    """Read one batch and start the cascade's decisions of its pairs in the pool
    (:func:`scnet_sfm.verify.decide.decide_without_network`); returns what
    :func:`submit_chunk` needs. Pairs too small to score are left out: they are rejected."""
    inputs = [reader.read(p) for p in chunk if len(p.matches) >= MIN_CORRESPONDENCES]
    probes = [
        pool.submit(decide_without_network, reader, item, options) if options.cascade else None
        for item in inputs
    ]
    return chunk, inputs, probes


def submit_chunk(pool: ThreadPoolExecutor, model, reader, probed, device, options):
    """Start scoring and deciding the batch's pairs that the cascade left undecided; returns
    what :func:`collect_chunk` needs.

    On a GPU the network scores them here, one pair at a time, and their decisions start in
    the pool; on a CPU each pair is scored and decided in the pool (:func:`scored_decision`).
    Pairs are decided in parallel threads (pycolmap's estimator, OpenCV's and torch's kernels
    release the GIL, each estimation is seeded and each pair is scored alone on one thread,
    so results do not depend on the thread count or on the overlap).
    """
    chunk, inputs, probes = probed
    verdicts = [probe.result() if probe is not None else None for probe in probes]
    undecided = [item for item, verdict in zip(inputs, verdicts, strict=True) if verdict is None]
    on_gpu = device.type != "cpu"
    scores = iter(predict_logits(model, undecided, device) if undecided and on_gpu else [])
    outcomes = []
    for item, verdict in zip(inputs, verdicts, strict=True):
        # Each outcome is a call that gives (logits, geometry): logits None for the cascade's.
        if verdict is not None:
            outcomes.append((item, lambda geometry=verdict.geometry: (None, geometry)))
        elif on_gpu:
            task = pool.submit(decision_of, reader, item, next(scores), options)
            outcomes.append((item, task.result))
        else:
            task = pool.submit(scored_decision, model, reader, item, device, options)
            outcomes.append((item, task.result))
    return chunk, outcomes


def scored_decision(model, reader, item: PairInput, device, options: VerifyOptions):
    """(logits, geometry) of one pair scored on the CPU in the calling thread (torch is limited
    to one thread for the whole run: :func:`run_batches`)."""
    return decision_of(reader, item, score_pair(model, item.corr, device), options)


def decision_of(reader, item: PairInput, logits, options: VerifyOptions):
    """(logits, geometry) of one scored pair (:func:`scnet_sfm.verify.decide.decide`)."""
    return logits, decide(reader, item, logits, options)


def collect_chunk(submitted, on_pair) -> list[DecidedPair]:
    """The verdicts of one submitted batch, in pair order; ``on_pair`` runs in this thread for
    each pair with enough matches to decide (logits None where the cascade decided it). A pair
    too small to score counts as scored: it is rejected."""
    chunk, outcomes = submitted
    decided = {}
    for item, outcome in outcomes:
        logits, geometry = outcome()
        by_cascade = logits is None
        scored = by_cascade or has_scores(logits)
        decided[item.pair.pair_id] = geometry, scored, by_cascade
        if on_pair is not None:
            on_pair(item, logits, geometry)
    return [
        DecidedPair(
            p.image_id1, p.image_id2, len(p.matches), *decided.get(p.pair_id, (None, True, False))
        )
        for p in chunk
    ]


def progress_bar(total: int, enabled: bool):
    """A tqdm bar on stderr (a context manager)."""
    from tqdm import tqdm

    return tqdm(total=total, unit="pair", desc="verify", disable=not enabled, leave=False)

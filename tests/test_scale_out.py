"""`verify` past one process: torchrun ranks and --shard jobs write shard files, one writer
commits them, and the database ends identical to a single-process run's."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch.multiprocessing as mp
from click.testing import CliRunner
from conftest import free_port, join_as_rank, start_verify

from scnet_sfm.cli import main
from scnet_sfm.colmap import ColmapDatabase, exclusive_run, journal_path
from scnet_sfm.errors import ConfigError, ScnetError
from scnet_sfm.verify import Shard, VerifyOptions, VerifyRun, merge_shards, verify_database
from scnet_sfm.verify.shards import PROGRESS_NAME, batch_files, default_shard_dir

QUIET = VerifyRun(progress=False, backup=False)


def geometries(path: Path) -> dict[int, tuple]:
    """Every stored geometry, field by field as bytes: configuration, inliers, E, F, H, pose."""
    found = {}
    with ColmapDatabase(path) as db:
        for pair_id in db.pair_ids():
            geometry = db.geometry(*pycolmap.pair_id_to_image_pair(pair_id))
            if geometry is None:
                continue
            pose = geometry.cam2_from_cam1
            found[pair_id] = (
                int(geometry.config),
                np.asarray(geometry.inlier_matches).tobytes(),
                *(_bytes(getattr(geometry, name)) for name in "EFH"),
                None if pose is None else _bytes(np.r_[pose.rotation.quat, pose.translation]),
            )
    return found


def _bytes(value) -> bytes | None:
    return None if value is None else np.asarray(value).tobytes()


def raw_matches(path: Path) -> dict[int, bytes]:
    with ColmapDatabase(path) as db:
        return {p.pair_id: p.matches.tobytes() for p in db.iter_pairs()}


@pytest.fixture
def scene_and_reference(make_scene, tiny_weights, tmp_path):
    """A 10-image synthetic database and the geometries one process writes into a copy."""
    scene = make_scene(images_per_camera=5)
    reference = tmp_path / "reference.db"
    reference.write_bytes(scene.database_path.read_bytes())
    verify_database(reference, VerifyOptions(weights=tiny_weights), QUIET)
    expected = geometries(reference)
    assert len(expected) > 30
    return scene.database_path, expected


def torchrun_verify(path: Path, weights: Path, *extra: str) -> subprocess.Popen:
    launcher = ("-m", "torch.distributed.run", "--nproc-per-node", "2")
    launcher += ("--master-port", str(free_port()))
    return start_verify(path, weights, "--no-backup", *extra, launcher=launcher)


def finished(process: subprocess.Popen, timeout_s: float = 240) -> tuple[int, str, str]:
    stdout, stderr = process.communicate(timeout=timeout_s)
    return process.returncode, stdout, stderr


def test_two_torchrun_ranks_write_what_one_process_writes(scene_and_reference, tiny_weights):
    path, expected = scene_and_reference
    before = raw_matches(path)
    code, stdout, stderr = finished(torchrun_verify(path, tiny_weights, "--json"))
    assert code == 0, stderr[-2000:]
    report = json.loads(stdout)  # rank 0 alone reports, for the whole job
    assert report["pairs_verified"] + report["pairs_rejected"] == report["pairs_total"] == 45
    assert report["graph_pairs"] == len(expected)
    assert geometries(path) == expected
    assert raw_matches(path) == before
    assert not default_shard_dir(path).exists()  # committed shard files are removed


def test_killed_rank_loses_only_its_unfinished_pairs_and_a_rerun_completes(
    scene_and_reference, tiny_weights
):
    path, expected = scene_and_reference
    before = raw_matches(path)
    process = torchrun_verify(path, tiny_weights, "--batch-size", "1", "--num-threads", "1")
    progress = default_shard_dir(path) / "1-of-2" / PROGRESS_NAME
    state = wait_for_progress(progress, process, pairs=3)
    assert state["pairs_done"] < state["pairs_total"], "rank 1 finished before it was killed"
    os.kill(state["pid"], signal.SIGKILL)
    code, _, _ = finished(process)
    assert code != 0

    with contextlib.closing(sqlite3.connect(path)) as connection, connection:
        assert connection.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert raw_matches(path) == before
    assert geometries(path) == {}  # nothing is committed before every rank has finished
    kept = len(batch_files(default_shard_dir(path)))
    assert kept >= 3  # the killed rank's finished batches survive it

    code, _, stderr = finished(torchrun_verify(path, tiny_weights))
    assert code == 0, stderr[-2000:]
    assert geometries(path) == expected
    assert raw_matches(path) == before
    assert not default_shard_dir(path).exists()


def wait_for_progress(path: Path, process, pairs: int, timeout_s: float = 180) -> dict:
    deadline = time.time() + timeout_s
    while time.time() < deadline and process.poll() is None:
        with contextlib.suppress(FileNotFoundError, json.JSONDecodeError):
            state = json.loads(path.read_text())
            if state["pairs_done"] >= pairs:
                return state
        time.sleep(0.01)
    raise AssertionError(f"no progress in {path}: {process.poll()=}")


def test_a_killed_shard_job_resumes_where_it_stopped(make_scene, tiny_weights):
    path = make_scene(images_per_camera=5).database_path
    one_at_a_time = ("--batch-size", "1", "--num-threads", "1")
    process = start_verify(path, tiny_weights, "--shard", "1/2", *one_at_a_time)
    state = wait_for_progress(default_shard_dir(path) / "1-of-2" / PROGRESS_NAME, process, 3)
    process.send_signal(signal.SIGKILL)
    process.wait()
    done = len(batch_files(default_shard_dir(path)))
    assert 3 <= done < state["pairs_total"]
    run = VerifyRun(progress=False, shard=Shard(1, 2))
    report = verify_database(path, VerifyOptions(weights=tiny_weights), run)
    assert report.pairs_total == state["pairs_total"] - done  # only the unfinished pairs
    assert not journal_path(path).exists()  # a shard job never writes the database


def invoke(*args) -> object:
    return CliRunner().invoke(main, [str(a) for a in args])


def test_shard_jobs_and_a_merge_write_what_one_process_writes(scene_and_reference, tiny_weights):
    path, expected = scene_and_reference
    before = path.read_bytes()
    common = ("--weights", tiny_weights, "--quiet", "--no-backup")
    result = invoke("verify", path, "--shard", "0/2", *common)
    assert result.exit_code == 0, result.output
    assert "shard 0-of-2" in result.output
    assert path.read_bytes() == before  # shard jobs only read the database

    result = invoke("verify", path, "--merge", "--json", *common)
    assert result.exit_code == 0, result.output
    partial = json.loads(result.output)
    assert 0 < partial["pairs_pending"] < 45
    assert partial["graph_pairs"] == 0  # the stage waits for every verdict

    assert invoke("verify", path, "--shard", "1/2", *common).exit_code == 0
    result = invoke("verify", path, "--merge", "--json", *common)
    assert result.exit_code == 0, result.output
    merged = json.loads(result.output)
    assert merged["pairs_pending"] == 0
    assert merged["pairs_verified"] + merged["pairs_rejected"] == merged["pairs_pending"] + 45 - (
        partial["pairs_verified"] + partial["pairs_rejected"]
    )
    assert merged["graph_pairs"] == len(expected)
    assert geometries(path) == expected
    done = path.read_bytes()
    assert invoke("verify", path, "--merge", *common).exit_code == 0
    assert path.read_bytes() == done  # an idle merge touches nothing


def test_merge_refuses_verdicts_of_other_settings_in_one_line(synthetic_scene, tiny_weights):
    path = synthetic_scene.database_path
    run = VerifyRun(progress=False, shard=Shard(0, 1))
    verify_database(path, VerifyOptions(weights=tiny_weights), run)
    before = path.read_bytes()
    result = invoke("verify", path, "--merge", "--weights", tiny_weights, "--max-error", "2")
    assert result.exit_code == 1
    assert "made with other settings" in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert path.read_bytes() == before
    assert batch_files(default_shard_dir(path))  # nothing lost


def test_verdicts_whose_raw_matches_changed_are_dropped(synthetic_scene, tiny_weights):
    path = synthetic_scene.database_path
    options = VerifyOptions(weights=tiny_weights)
    verify_database(path, options, VerifyRun(progress=False, shard=Shard(0, 1)))
    with pycolmap.Database.open(path) as database:  # re-matched after the shard job
        first = pycolmap.pair_id_to_image_pair(min(raw_matches(path)))
        matches = database.read_matches(*first)
        database.delete_matches(*first)
        database.write_matches(*first, matches[:-5])
    report = merge_shards(path, options, QUIET)
    assert report.shard_stale == 1
    assert report.pairs_pending == 1
    assert "dropped: the raw matches changed" in report.summary()
    report = verify_database(path, options, QUIET)  # verifies just that pair
    assert report.pairs_verified + report.pairs_rejected == 1


def test_shards_split_pairs_disjointly_and_evenly():
    pair_ids = [
        pycolmap.image_pair_to_pair_id(a, b) for a in range(1, 60) for b in range(a + 1, 61)
    ]
    owners = [[Shard(i, 4).owns(p) for i in range(4)] for p in pair_ids]
    assert all(sum(row) == 1 for row in owners)
    counts = np.sum(owners, axis=0)
    assert counts.min() > 0.9 * len(pair_ids) / 4
    assert Shard.parse("3/8") == Shard(3, 8)
    for text in ("8/8", "a/2", "2", "-1/4"):
        with pytest.raises(ConfigError):
            Shard.parse(text)


def test_a_split_dry_run_is_refused(synthetic_scene, tiny_weights):
    run = VerifyRun(progress=False, dry_run=True, shard=Shard(0, 2))
    with pytest.raises(ConfigError, match="dry run cannot be split"):
        verify_database(synthetic_scene.database_path, VerifyOptions(weights=tiny_weights), run)


def test_a_merge_while_a_shard_job_runs_commits_what_has_finished(
    scene_and_reference, tiny_weights
):
    path, expected = scene_and_reference
    one_at_a_time = ("--batch-size", "1", "--num-threads", "1")
    process = start_verify(path, tiny_weights, "--shard", "0/1", *one_at_a_time)
    wait_for_progress(default_shard_dir(path) / "0-of-1" / PROGRESS_NAME, process, 3)
    options = VerifyOptions(weights=tiny_weights)
    early = merge_shards(path, options, QUIET)
    assert early.pairs_verified + early.pairs_rejected >= 3
    assert early.pairs_pending > 0 and early.graph_pairs == 0
    assert process.wait(timeout=240) == 0
    merge_shards(path, options, QUIET)
    assert geometries(path) == expected


def rank_worker(rank: int, port: int, path: str, weights: str, errors: str) -> None:
    join_as_rank(rank, 2, port)
    try:
        verify_database(Path(path), VerifyOptions(weights=Path(weights)), QUIET)
    except ScnetError as error:
        (Path(errors) / f"rank{rank}.txt").write_text(str(error))


def test_a_user_error_on_rank_zero_stops_every_rank_with_one_line(
    synthetic_scene, tiny_weights, tmp_path
):
    path = synthetic_scene.database_path
    before = path.read_bytes()
    with exclusive_run(path):  # another run is writing this database
        args = (free_port(), str(path), str(tiny_weights), str(tmp_path))
        mp.spawn(rank_worker, args=args, nprocs=2, join=True)
    assert "another scnet-sfm run is writing" in (tmp_path / "rank0.txt").read_text()
    assert "rank 0 could not start" in (tmp_path / "rank1.txt").read_text()
    assert path.read_bytes() == before

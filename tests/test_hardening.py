"""What a new user hit (issue 14): read-only and locked databases, NaN, backups, batch-size
independence, corrupt rows, two runs at once, and the wording of errors and summaries."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sqlite3
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
from click.testing import CliRunner
from conftest import wait_for_journal_lines

from scnet_sfm.cli import main
from scnet_sfm.colmap import lock_path, open_read_only
from scnet_sfm.errors import WeightsError
from scnet_sfm.model import SCNet, SCNetConfig
from scnet_sfm.model.weights import load_weights, save_weights
from scnet_sfm.verify import VerifyOptions, VerifyReport, VerifyRun, verify_database

QUIET = VerifyRun(progress=False, backup=False)


def digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ------------------------------------------------------------------------------- weights


def test_mis_shaped_weights_name_the_keys(tmp_path):
    model = SCNet(SCNetConfig.preset("tiny"))
    path = save_weights(model, tmp_path / "w.safetensors")
    from safetensors.torch import load_file, save_file

    state = load_file(str(path))
    state["head.weight"] = torch.zeros(3, 3)  # unexpected
    key = "layers.0.head.weight"
    state[key] = torch.zeros(7, 7)  # mis-shaped
    save_file(state, str(path), metadata={"config": json.dumps(model.config.to_dict())})
    with pytest.raises(WeightsError) as error:
        load_weights(path)
    message = str(error.value)
    assert "\n" not in message
    assert "0 missing" not in message
    assert f"1 mis-shaped: {key} (7, 7)" in message
    assert "1 unexpected: head.weight" in message


def test_non_finite_weights_are_refused_when_loading(tmp_path):
    model = SCNet(SCNetConfig.preset("tiny"))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.fill_(float("nan"))  # what a diverged training run saves
    path = save_weights(model, tmp_path / "nan.safetensors")
    with pytest.raises(WeightsError, match="NaN or infinite") as error:
        load_weights(path)
    assert "\n" not in str(error.value)


# ------------------------------------------------------------------------------- summary


def test_summary_says_one_pair_not_one_pairs():
    report = VerifyReport("x.db", pairs_total=1, pairs_verified=1, inliers=1, matches=1)
    summary = report.summary()
    assert "1 pair verified" in summary
    assert "1 inlier of 1 match;" in summary
    assert "1 pairs" not in summary
    assert "2 matches" in VerifyReport("x.db", matches=2).summary()


# ------------------------------------------------------------------------------- corrupt rows


def corrupt_first_pair(path: Path, change) -> tuple[str, str]:
    """Replace the first pair's matches row by ``change(matches) -> (rows, blob)``; returns the
    pair's image names."""
    with contextlib.closing(sqlite3.connect(path)) as connection, connection:
        pair_id, rows, data = connection.execute(
            "SELECT pair_id, rows, data FROM matches WHERE rows > 0 ORDER BY pair_id LIMIT 1"
        ).fetchone()
        matches = np.frombuffer(data, dtype=np.uint32).reshape(rows, 2).copy()
        rows, data = change(matches)
        connection.execute(
            "UPDATE matches SET rows = ?, data = ? WHERE pair_id = ?", (rows, data, pair_id)
        )
        names = dict(connection.execute("SELECT image_id, name FROM images"))
    return tuple(names[i] for i in pycolmap.pair_id_to_image_pair(pair_id))


def index_past_keypoints(matches):
    matches[0, 1] = 10**6
    return len(matches), matches.tobytes()


def short_blob(matches):
    return len(matches), matches.tobytes()[:-8]


@pytest.mark.parametrize(
    ("change", "problem"),
    [(index_past_keypoints, "matches keypoint 1000000 of"), (short_blob, "matches blob of")],
)
def test_corrupt_matches_are_one_line_naming_the_pair(
    synthetic_scene, tiny_weights, change, problem
):
    path = synthetic_scene.database_path
    names = corrupt_first_pair(path, change)
    before, listing = digest(path), sorted(p.name for p in path.parent.iterdir())
    result = CliRunner().invoke(main, ["verify", str(path), "--weights", str(tiny_weights)])
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert problem in result.stderr
    assert f"pair ({names[0]!r}, {names[1]!r})" in result.stderr
    assert digest(path) == before
    assert sorted(p.name for p in path.parent.iterdir()) == listing  # no backup, no journal


# ------------------------------------------------------------------------------- read-only


def without_root_override(command: list[str]) -> list[str]:
    """``command`` run as a user whom file permissions bind. CI runs as root, which they do
    not bind: drop CAP_DAC_OVERRIDE from the bounding set (the user stays root, so the test's
    files stay readable)."""
    if os.geteuid() != 0:
        return command
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("running as root without setpriv: file permissions cannot bind this test")
    prefix = [setpriv, "--bounding-set=-dac_override"]
    if subprocess.run([*prefix, "true"], check=False).returncode != 0:
        pytest.skip("setpriv cannot drop CAP_DAC_OVERRIDE here (no CAP_SETPCAP)")
    return [*prefix, *command]


def verify_process(path: Path, weights: Path, *flags: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "scnet_sfm.cli", "verify", str(path), "--weights"]
    command += [str(weights), "--quiet", *flags]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        without_root_override(command), env=env, capture_output=True, text=True, check=False
    )


@contextlib.contextmanager
def read_only(*paths: Path):
    modes = [path.stat().st_mode for path in paths]
    for path in paths:
        path.chmod(0o555 if path.is_dir() else 0o444)
    try:
        yield
    finally:
        for path, mode in zip(paths, modes, strict=True):
            path.chmod(mode)


def folder_listing(path: Path) -> list[str]:
    return sorted(p.name for p in path.parent.iterdir())


@pytest.mark.parametrize(
    ("read_only_paths", "message"),
    [
        (lambda db: [db], "is read-only (Permission denied)"),
        (lambda db: [db.parent], "is writable but its folder"),
    ],
    ids=["file", "folder"],
)
def test_read_only_database_is_one_line_and_leaves_nothing(
    synthetic_scene, tiny_weights, read_only_paths, message
):
    path = synthetic_scene.database_path
    before, listing = digest(path), folder_listing(path)
    with read_only(*read_only_paths(path)):
        result = verify_process(path, tiny_weights)
    assert result.returncode == 1, result.stderr
    assert result.stderr.strip().count("\n") == 0, result.stderr  # no glog warning either
    assert message in result.stderr
    assert digest(path) == before
    assert folder_listing(path) == listing  # no .bak, -wal, -shm or lock


def test_dry_run_and_output_read_a_read_only_database(synthetic_scene, tiny_weights, tmp_path):
    path = synthetic_scene.database_path
    output_folder = tmp_path / "out"
    output_folder.mkdir()
    output = output_folder / "verified.db"
    before, listing = digest(path), folder_listing(path)
    with read_only(path, path.parent):
        dry = verify_process(path, tiny_weights, "--dry-run")
        copied = verify_process(path, tiny_weights, "--output", str(output))
    assert dry.returncode == 0, dry.stderr
    assert "dry run" in dry.stdout
    assert copied.returncode == 0, copied.stderr
    assert "0 pairs verified" not in copied.stdout
    assert digest(path) == before
    assert folder_listing(path) == listing


def test_dry_run_and_output_read_a_locked_database(synthetic_scene, tiny_weights, tmp_path):
    path = synthetic_scene.database_path
    options = VerifyOptions(weights=tiny_weights)
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")  # as COLMAP holds it while it writes
    try:
        dry = verify_database(path, options, VerifyRun(progress=False, dry_run=True))
        output = tmp_path / "verified.db"
        copied = verify_database(path, options, VerifyRun(progress=False, output=output))
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert dry.pairs_verified == copied.pairs_verified == len(synthetic_scene.true_inliers)


# ------------------------------------------------------------------------------- backups


def geometry_rows(path: Path) -> int:
    with open_read_only(path) as reader:
        return reader.num_verified_pairs()


def test_one_backup_of_the_original_and_none_when_nothing_is_written(synthetic_scene, tiny_weights):
    path = synthetic_scene.database_path
    options = VerifyOptions(weights=tiny_weights)
    first = verify_database(path, options, VerifyRun(progress=False))
    backup = Path(f"{path}.bak")
    assert (first.backup, first.backup_made) == (str(backup), True)
    assert f"backup {backup} (made now)" in first.summary()
    assert geometry_rows(backup) == 0  # the original, before any geometry was written

    before = digest(path)
    idle = verify_database(path, options, VerifyRun(progress=False))
    assert idle.pairs_skipped == idle.pairs_total and idle.backup is None
    assert digest(path) == before  # nothing to do: not even opened for writing

    again = verify_database(path, options, VerifyRun(progress=False, overwrite=True))
    assert (again.backup, again.backup_made) == (str(backup), False)
    assert f"backup {backup} (of the original" in again.summary()
    assert geometry_rows(backup) == 0
    assert sorted(p.name for p in path.parent.glob("*.bak*")) == [backup.name]


# ------------------------------------------------------------------------------- two runs


def test_a_second_run_on_one_database_refuses_and_a_killed_run_leaves_no_lock(
    make_scene, tiny_weights
):
    path = make_scene(images_per_camera=5).database_path  # 45 pairs
    command = [sys.executable, "-m", "scnet_sfm.cli", "verify", str(path), "--weights"]
    command += [str(tiny_weights), "--batch-size", "1", "--quiet", "--no-backup"]
    first = subprocess.Popen(
        command, env={**os.environ, "OMP_NUM_THREADS": "1"}, stderr=subprocess.PIPE
    )
    try:
        wait_for_journal_lines(path, first, 1)
        second = CliRunner().invoke(main, ["verify", str(path), "--weights", str(tiny_weights)])
        assert first.poll() is None, "the first run finished before the second started"
    finally:
        first.kill()  # SIGKILL: the OS drops its lock
        first.wait()
        first.stderr.close()
    assert second.exit_code == 1, second.output
    assert len(second.stderr.strip().splitlines()) == 1, second.stderr
    assert "another scnet-sfm run is writing to" in second.stderr
    assert not list(path.parent.glob("*.bak*"))

    report = verify_database(path, VerifyOptions(weights=tiny_weights), QUIET)
    assert report.pairs_skipped + report.pairs_verified + report.pairs_rejected == 45
    assert not lock_path(path).exists()


# ------------------------------------------------------------------------------- NaN


def test_pairs_the_network_cannot_score_get_colmaps_estimation(synthetic_scene, tiny_weights):
    path = synthetic_scene.database_path
    with pycolmap.Database.open(path) as db:
        for camera in db.read_all_cameras():  # no distortion: 1e30 px stays a finite ray
            focal, cx, cy, _ = camera.params
            camera.model = pycolmap.CameraModelId.SIMPLE_PINHOLE
            camera.params = [focal, cx, cy]
            db.update_camera(camera)
        keypoints = np.asarray(db.read_keypoints(1)).copy()
        keypoints[np.asarray(db.read_matches(1, 2))[0, 0], :2] = 1e30  # finite, absurd
        db.update_keypoints(1, keypoints.astype(np.float32))
        image1_pairs = sum(1 in pycolmap.pair_id_to_image_pair(p) for p in db.read_num_matches()[0])
    # Without the cascade, which would decide these pairs by their model before the network.
    report = verify_database(path, VerifyOptions(weights=tiny_weights, cascade=False), QUIET)
    assert report.pairs_unscored == image1_pairs
    assert report.pairs_verified == report.pairs_total  # COLMAP's estimation finds them
    assert report.to_dict()["pairs_unscored"] == image1_pairs
    assert f"{image1_pairs} pairs with non-finite network scores" in report.summary()
    assert "non-finite" not in VerifyReport("x.db").summary()


# ------------------------------------------------------------------------------- batch size


def test_a_pairs_logits_do_not_depend_on_what_shares_its_batch(synthetic_scene, tiny_weights):
    from scnet_sfm.colmap import ColmapDatabase
    from scnet_sfm.inputs import PairReader
    from scnet_sfm.verify.predict import load_model, predict_logits

    model = load_model(tiny_weights, torch.device("cpu"))
    with ColmapDatabase(synthetic_scene.database_path) as db:
        reader = PairReader(db)
        inputs = [reader.read(pair) for pair in db.iter_pairs()]
    short = replace(inputs[1], corr=inputs[1].corr[:100])  # padded when batched with others
    together = predict_logits(model, [inputs[0], short, inputs[2]], torch.device("cpu"))
    for item, logits in zip([inputs[0], short, inputs[2]], together, strict=True):
        alone = predict_logits(model, [item], torch.device("cpu"))[0]
        assert alone.tobytes() == logits.tobytes()


def geometries(path: Path) -> dict[int, tuple | None]:
    """Every pair's stored geometry as bytes: config, inliers, F, E, H, relative pose."""
    from scnet_sfm.colmap import ColmapDatabase

    def as_bytes(value) -> bytes:
        return b"" if value is None else np.asarray(value).tobytes()

    with ColmapDatabase(path) as db:
        stored = {p: db.geometry(*pycolmap.pair_id_to_image_pair(p)) for p in db.pair_ids()}
    return {
        pair_id: None
        if g is None
        else (
            int(g.config),
            as_bytes(g.inlier_matches),
            as_bytes(g.F),
            as_bytes(g.E),
            as_bytes(g.H),
            as_bytes(g.cam2_from_cam1.matrix() if g.cam2_from_cam1 else None),
        )
        for pair_id, g in stored.items()
    }


@pytest.mark.parametrize("mode", ["hybrid", "threshold"])
def test_geometries_do_not_depend_on_batch_size_or_threads(
    make_scene, tiny_weights, tmp_path, mode
):
    path = make_scene(inlier_match_ratio=0.4, images_per_camera=4).database_path  # 28 pairs
    options = VerifyOptions(weights=tiny_weights, mode=mode)
    written = {}
    for batch_size, threads in ((2, 1), (16, 1), (16, 2)):
        output = tmp_path / f"b{batch_size}-t{threads}.db"
        run = VerifyRun(progress=False, batch_size=batch_size, num_threads=threads, output=output)
        verify_database(path, options, run)
        written[batch_size, threads] = geometries(output)
    assert any(written[16, 1].values())
    assert written[2, 1] == written[16, 1] == written[16, 2]

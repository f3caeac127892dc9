"""colmap: validation without side effects, copies, reading, writing, journal, kill safety."""

from __future__ import annotations

import contextlib
import os
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from scnet_sfm.colmap import (
    ColmapDatabase,
    PairVerdict,
    append_journal,
    backup_database,
    check_database,
    check_write_lock_free,
    copy_database,
    journal_path,
    load_journal,
    reset_journal,
)
from scnet_sfm.errors import DatabaseError

CONFIG = pycolmap.TwoViewGeometryConfiguration


def folder_state(path: Path) -> tuple[bytes, list[str]]:
    """The file's bytes and the names next to it, to prove that nothing was modified."""
    return path.read_bytes() if path.is_file() else b"", sorted(os.listdir(path.parent))


def matches_table(path: Path) -> list[tuple]:
    with contextlib.closing(sqlite3.connect(f"{path.as_uri()}?mode=ro", uri=True)) as connection:
        return connection.execute("SELECT * FROM matches ORDER BY pair_id").fetchall()


def sql(path: Path, statement: str, *parameters: object) -> None:
    with contextlib.closing(sqlite3.connect(path)) as connection, connection:
        connection.execute(statement, parameters)
    connection.close()


def leave_hot_wal(path: Path, statement: str) -> None:
    """Commit ``statement`` into the WAL and die without checkpointing, as a killed COLMAP."""
    script = (
        "import os, sqlite3, sys\n"
        "connection = sqlite3.connect(sys.argv[1])\n"
        "connection.execute('PRAGMA wal_autocheckpoint = 0')\n"
        "connection.execute(sys.argv[2])\n"
        "connection.commit()\n"
        "os._exit(0)\n"
    )
    subprocess.run([sys.executable, "-c", script, str(path), statement], check=True)
    assert Path(f"{path}-wal").stat().st_size > 0


def geometry_with(inliers: np.ndarray, config=CONFIG.UNCALIBRATED) -> pycolmap.TwoViewGeometry:
    geometry = pycolmap.TwoViewGeometry()
    geometry.config = config
    geometry.F = np.arange(9, dtype=np.float64).reshape(3, 3)
    geometry.inlier_matches = np.asarray(inliers, dtype=np.uint32)
    return geometry


# --------------------------------------------------------------------------- check_database


def test_check_accepts_a_database_and_leaves_it_untouched(synthetic_scene):
    path = synthetic_scene.database_path
    before = folder_state(path)
    check_database(path)
    assert folder_state(path) == before


def test_check_missing_file_creates_nothing(tmp_path):
    with pytest.raises(DatabaseError, match="not found"):
        check_database(tmp_path / "missing.db")
    assert os.listdir(tmp_path) == []


def test_check_directory(tmp_path):
    with pytest.raises(DatabaseError, match="is a directory"):
        check_database(tmp_path)


@pytest.mark.parametrize("content", [b"", b"not a database\n" * 100])
def test_check_not_sqlite(tmp_path, content):
    path = tmp_path / "text.db"
    path.write_bytes(content)
    before = folder_state(path)
    with pytest.raises(DatabaseError, match="not an SQLite file"):
        check_database(path)
    assert folder_state(path) == before


def test_check_sqlite_but_not_colmap(tmp_path):
    path = tmp_path / "other.db"
    sql(path, "CREATE TABLE cameras (camera_id INTEGER)")
    before = folder_state(path)
    with pytest.raises(DatabaseError, match=r"not a COLMAP database \(missing tables: images"):
        check_database(path)
    assert folder_state(path) == before


def test_check_colmap_without_matches(tmp_path):
    path = tmp_path / "empty.db"
    pycolmap.Database.open(path).close()
    before = folder_state(path)
    with pytest.raises(DatabaseError, match="has no matches; run COLMAP feature matching"):
        check_database(path)
    assert folder_state(path) == before


def test_check_locked_by_another_writer(synthetic_scene):
    path = synthetic_scene.database_path
    before = folder_state(path)[0]
    writer = sqlite3.connect(path, isolation_level=None)
    try:
        writer.execute("BEGIN IMMEDIATE")
        with pytest.raises(DatabaseError, match="locked by another process"):
            check_database(path)
        check_database(path, writable=False)  # readers are not blocked in WAL mode
    finally:
        writer.close()
    assert folder_state(path)[0] == before


def test_check_leaves_a_hot_wal_alone(synthetic_scene):
    path = synthetic_scene.database_path
    leave_hot_wal(path, "UPDATE images SET name = 'renamed.png' WHERE image_id = 1")
    before = folder_state(path)
    wal_before = Path(f"{path}-wal").read_bytes()
    check_database(path)
    check_write_lock_free(path)  # what verify probes under its run lock
    assert folder_state(path) == before
    assert Path(f"{path}-wal").read_bytes() == wal_before


# --------------------------------------------------------------------------- copies


def test_backup_of_a_wal_database_is_consistent_and_kept_once(synthetic_scene):
    path = synthetic_scene.database_path
    leave_hot_wal(path, "UPDATE images SET name = 'renamed.png' WHERE image_id = 1")
    before = folder_state(path)

    backup, made = backup_database(path)

    assert (backup.name, made) == ("database.db.bak", True)
    assert folder_state(path)[0] == before[0]
    assert not Path(f"{backup}-wal").exists()
    with contextlib.closing(sqlite3.connect(f"{backup.as_uri()}?mode=ro", uri=True)) as connection:
        assert connection.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        name = connection.execute("SELECT name FROM images WHERE image_id = 1").fetchone()
    assert name == ("renamed.png",)  # the committed WAL content is in the copy
    assert matches_table(backup) == matches_table(path)
    original = backup.read_bytes()
    sql(path, "UPDATE images SET name = 'changed.png' WHERE image_id = 1")
    assert backup_database(path) == (backup, False)  # the original's backup stays as it was
    assert backup.read_bytes() == original
    assert not Path(f"{path}.bak1").exists()


def test_backup_to_an_explicit_path(synthetic_scene, tmp_path):
    target = tmp_path / "saved.db"
    assert backup_database(synthetic_scene.database_path, target) == (target, True)
    assert matches_table(target) == matches_table(synthetic_scene.database_path)


def test_copy_database(synthetic_scene, tmp_path):
    copy = tmp_path / "copy.db"
    copy_database(synthetic_scene.database_path, copy)
    check_database(copy)
    assert matches_table(copy) == matches_table(synthetic_scene.database_path)
    with pytest.raises(DatabaseError, match="already exists"):
        copy_database(synthetic_scene.database_path, copy)


def test_fresh_copy_replaces_a_copy_and_its_sidecars(synthetic_scene, tmp_path):
    from scnet_sfm.colmap import fresh_copy

    copy = tmp_path / "run[1].db"  # glob characters in the name must not matter
    copy.write_bytes(b"old verified copy")
    sidecar = journal_path(copy)
    sidecar.write_text("old journal")
    shards = tmp_path / "run[1].db.scnet-sfm-shards" / "0-of-2"
    shards.mkdir(parents=True)
    (shards / "batch-00000001.h5").write_bytes(b"an earlier run's verdicts")
    neighbour = tmp_path / "run[1]-sparse.db"
    neighbour.write_text("another method's copy")
    fresh_copy(synthetic_scene.database_path, copy)
    check_database(copy)
    assert matches_table(copy) == matches_table(synthetic_scene.database_path)
    assert not sidecar.exists() and not shards.parent.exists() and neighbour.exists()


# --------------------------------------------------------------------------- reading


def test_reading_pairs_cameras_and_images(synthetic_scene):
    with ColmapDatabase(synthetic_scene.database_path) as db:
        assert len(db.images()) == 6
        assert len(db.cameras()) == 2
        pairs = db.raw_pairs()
        assert [pair.pair_id for pair in pairs] == sorted(synthetic_scene.true_inliers)
        assert len(pairs) == 15  # exhaustive over 6 images
        for pair in pairs:
            assert pair.image_id1 < pair.image_id2
            assert pair.pair_id == pycolmap.image_pair_to_pair_id(pair.image_id1, pair.image_id2)
            assert pair.matches.dtype == np.uint32
            assert pair.matches.shape == (db.num_matches()[pair.pair_id], 2)
            assert pair.matches[:, 0].max() < len(db.keypoints(pair.image_id1))
            assert pair.matches[:, 1].max() < len(db.keypoints(pair.image_id2))
        first = next(db.iter_pairs([pairs[3].pair_id]))
        np.testing.assert_array_equal(first.matches, pairs[3].matches)


def test_keypoints_are_colmap_pixel_coordinates(make_scene):
    """Noise-free keypoints equal COLMAP projections (top-left pixel centre at 0.5, 0.5)."""
    scene = make_scene(noise_px=0.0)
    reconstruction = scene.reconstruction
    checked = 0
    with ColmapDatabase(scene.database_path) as db:
        for image_id, image in reconstruction.images.items():
            keypoints = db.keypoints(image_id)
            camera = reconstruction.cameras[image.camera_id]
            for index, point2D in enumerate(image.points2D):
                if point2D.has_point3D():
                    xyz = reconstruction.points3D[point2D.point3D_id].xyz
                    projected = camera.img_from_cam(image.cam_from_world() * xyz)
                    np.testing.assert_allclose(keypoints[index], projected, atol=1e-3)
                    checked += 1
            assert keypoints.dtype == np.float64 and keypoints.shape[1] == 2
            # Pixel centres run from 0.5 to size - 0.5: all positions lie inside [0, size].
            assert (keypoints >= 0).all() and (keypoints <= [camera.width, camera.height]).all()
    assert checked == 6 * 300


def test_keypoint_cache_is_bounded_and_read_only(synthetic_scene):
    with ColmapDatabase(synthetic_scene.database_path, keypoint_cache_size=1) as db:
        first = db.keypoints(1)
        assert db.keypoints(1) is first
        assert not first.flags.writeable
        db.keypoints(2)
        assert db.keypoints(1) is not first  # evicted, read again
        np.testing.assert_array_equal(db.keypoints(1), first)


def test_use_outside_the_context_manager_is_an_error(synthetic_scene):
    with pytest.raises(DatabaseError, match="is not open"):
        ColmapDatabase(synthetic_scene.database_path).images()


def test_opening_a_locked_database_says_so(synthetic_scene):
    writer = sqlite3.connect(synthetic_scene.database_path, isolation_level=None)
    try:
        writer.execute("BEGIN IMMEDIATE")
        with (
            pytest.raises(DatabaseError, match="locked"),
            ColmapDatabase(synthetic_scene.database_path),
        ):
            pass
    finally:
        writer.close()


# --------------------------------------------------------------------------- writing


def test_write_read_back_replace_and_reject(synthetic_scene):
    path = synthetic_scene.database_path
    raw_before = matches_table(path)
    pair_ids = sorted(synthetic_scene.true_inliers)
    (a1, a2), (b1, b2) = (pycolmap.pair_id_to_image_pair(p) for p in pair_ids[:2])
    inliers_a = synthetic_scene.true_inliers[pair_ids[0]]
    inliers_b = synthetic_scene.true_inliers[pair_ids[1]]

    with ColmapDatabase(path) as db:
        verdicts = db.write_geometries([(a1, a2, geometry_with(inliers_a)), (b1, b2, None)])
        assert verdicts == [
            PairVerdict(pair_ids[0], db.num_matches()[pair_ids[0]], len(inliers_a)),
            PairVerdict(pair_ids[1], db.num_matches()[pair_ids[1]], 0),
        ]
        stored = db.geometry(a1, a2)
        assert stored.config == CONFIG.UNCALIBRATED
        np.testing.assert_array_equal(stored.inlier_matches, inliers_a)
        np.testing.assert_allclose(stored.F, np.arange(9).reshape(3, 3))
        assert db.geometry(b1, b2) is None
        assert db.verified_pair_ids() == {pair_ids[0]}

        # Replacing an existing row, and giving the pair in swapped order.
        db.write_geometries([(a2, a1, geometry_with(inliers_b[:20, ::-1]))])
        np.testing.assert_array_equal(db.geometry(a1, a2).inlier_matches, inliers_b[:20])

        db.write_geometries([(a1, a2, None)])  # rejecting deletes the row
        assert db.geometry(a1, a2) is None
        assert db.verified_pair_ids() == set()

    assert matches_table(path) == raw_before


def test_reopened_database_serves_the_mapper_view(synthetic_scene):
    """What we write is what pycolmap itself reads back, after closing and reopening."""
    pair_id = min(synthetic_scene.true_inliers)
    image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
    inliers = synthetic_scene.true_inliers[pair_id]
    with ColmapDatabase(synthetic_scene.database_path) as db:
        db.write_geometries([(image_id1, image_id2, geometry_with(inliers))])
    with pycolmap.Database.open(synthetic_scene.database_path) as database:
        ids, counts = database.read_two_view_geometry_num_inliers()
    assert (ids, counts) == ([pair_id], [len(inliers)])


@pytest.mark.parametrize(
    ("geometry", "message"),
    [
        (geometry_with(np.zeros((0, 2)), CONFIG.UNCALIBRATED), "pass None to reject"),
        (geometry_with([[0, 0]], CONFIG.UNDEFINED), "pass None to reject"),
        (geometry_with([[0, 0]], CONFIG.DEGENERATE), "pass None to reject"),
    ],
)
def test_unusable_geometries_are_refused_before_writing(synthetic_scene, geometry, message):
    pair_id = min(synthetic_scene.true_inliers)
    image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
    with ColmapDatabase(synthetic_scene.database_path) as db:
        good = (image_id1, image_id2, geometry_with([[1, 1]]))
        with pytest.raises(DatabaseError, match=message):
            db.write_geometries([good, (image_id1, image_id2 + 1, geometry)])
        assert db.verified_pair_ids() == set()  # the valid first item was not written either


def test_calibrated_needs_prior_focal_lengths(make_scene):
    scene = make_scene(prior_focal_length=False)
    image_id1, image_id2 = pycolmap.pair_id_to_image_pair(min(scene.true_inliers))
    with ColmapDatabase(scene.database_path) as db:
        with pytest.raises(DatabaseError, match="CALIBRATED needs both cameras"):
            db.write_geometries(
                [(image_id1, image_id2, geometry_with([[0, 0]], CONFIG.CALIBRATED))]
            )
        with pytest.raises(DatabaseError, match="has no raw matches"):
            db.write_geometries([(image_id1, image_id1, None)])


# --------------------------------------------------------------------------- journal


def test_journal_round_trip_and_reset(tmp_path):
    db_path = tmp_path / "database.db"
    assert load_journal(db_path) == {}
    append_journal(db_path, [PairVerdict(1, 50, 30), PairVerdict(2, 40, 0)])
    append_journal(db_path, [PairVerdict(1, 50, 25)])
    assert journal_path(db_path) == tmp_path / "database.db.scnet-sfm.jsonl"
    assert load_journal(db_path) == {1: PairVerdict(1, 50, 25), 2: PairVerdict(2, 40, 0)}
    reset_journal(db_path)
    assert load_journal(db_path) == {}
    reset_journal(db_path)  # resetting twice is fine


def test_journal_torn_line_is_ignored_and_not_glued_to_the_next(tmp_path):
    db_path = tmp_path / "database.db"
    append_journal(db_path, [PairVerdict(1, 50, 30)])
    with journal_path(db_path).open("ab") as journal:
        journal.write(b'{"pairs":[[2,40,')  # kill -9 during an append
    assert load_journal(db_path) == {1: PairVerdict(1, 50, 30)}
    append_journal(db_path, [PairVerdict(3, 60, 20)])
    assert load_journal(db_path) == {1: PairVerdict(1, 50, 30), 3: PairVerdict(3, 60, 20)}


def test_completed_pairs_must_agree_with_the_database(synthetic_scene):
    path = synthetic_scene.database_path
    accepted, rejected, stale = sorted(synthetic_scene.true_inliers)[:3]
    items = []
    for pair_id in (accepted, stale):
        image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
        items.append((image_id1, image_id2, geometry_with(synthetic_scene.true_inliers[pair_id])))
    items.append((*pycolmap.pair_id_to_image_pair(rejected), None))
    with ColmapDatabase(path) as db:
        append_journal(path, db.write_geometries(items))
        assert db.completed_pair_ids() == {accepted, rejected, stale}
    # As if the database had been rebuilt or restored behind the journal's back.
    sql(path, "DELETE FROM two_view_geometries WHERE pair_id = ?", stale)
    with ColmapDatabase(path) as db:
        assert db.completed_pair_ids() == {accepted, rejected}


# --------------------------------------------------------------------------- kill safety

WRITER_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    import pycolmap
    from scnet_sfm.colmap import ColmapDatabase, append_journal

    with ColmapDatabase(sys.argv[1]) as db:
        pairs = db.raw_pairs()
        for round_index in range(10**6):
            items = []
            for index, pair in enumerate(pairs):
                if (index + round_index) % 2:
                    items.append((pair.image_id1, pair.image_id2, None))
                    continue
                geometry = pycolmap.TwoViewGeometry()
                geometry.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
                geometry.F = np.eye(3)
                geometry.inlier_matches = pair.matches[: 20 + round_index % 7]
                items.append((pair.image_id1, pair.image_id2, geometry))
            append_journal(db.path, db.write_geometries(items))
            print("batch", flush=True)
    """
)


@pytest.mark.parametrize("batches_before_kill", [1, 6])
def test_sigkill_during_writes_leaves_a_sound_database(synthetic_scene, batches_before_kill):
    """The writer is always inside its next batch (transaction or journal append) when killed."""
    path = synthetic_scene.database_path
    raw_before = matches_table(path)
    writer = subprocess.Popen(
        [sys.executable, "-c", WRITER_SCRIPT, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        for _ in range(batches_before_kill):
            assert writer.stdout.readline() == "batch\n"
    finally:
        writer.kill()  # SIGKILL: no cleanup of any kind
        writer.wait()
        writer.stdout.close()

    with contextlib.closing(sqlite3.connect(path)) as connection, connection:
        assert connection.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    connection.close()
    assert matches_table(path) == raw_before
    journal = load_journal(path)
    assert len(journal) == len(synthetic_scene.true_inliers)
    with ColmapDatabase(path) as db:  # the lock died with the writer
        completed = db.completed_pair_ids()
        assert completed <= set(journal)
        db.write_geometries([(*pycolmap.pair_id_to_image_pair(min(journal)), None)])

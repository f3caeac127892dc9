"""`scnet-sfm demo`: a rendered scene with known cameras through the whole chain."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
from click.testing import CliRunner

from scnet_sfm.cli import main
from scnet_sfm.demo import DemoOptions, arc_views, demo
from scnet_sfm.verify import VerifyRun

needs_rerun = pytest.mark.skipif(
    importlib.util.find_spec("rerun") is None, reason="rerun-sdk needs Python >= 3.11"
)


@pytest.fixture(autouse=True)
def _no_rerun_analytics(monkeypatch):
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


@pytest.fixture(scope="module")
def finished_demo(tmp_path_factory):
    workspace = tmp_path_factory.mktemp("demo")
    record = importlib.util.find_spec("rerun") is not None
    report = demo(workspace, verify_run=VerifyRun(device="cpu"), record=record, progress=False)
    return workspace, report


def test_demo_registers_every_view_close_to_the_true_cameras(finished_demo):
    scores = finished_demo[1].scores
    assert scores.registered_images == scores.gt_images == DemoOptions().num_views
    assert scores.centre_error_max < 0.1  # scene units; the cameras stand 10 from the centre
    assert scores.rotation_error_max < 2.0
    assert finished_demo[1].run.verify.pairs_verified > 0
    summary = finished_demo[1].summary()
    assert "8 of 8 images registered" in summary and "camera centres off by" in summary


@needs_rerun
def test_demo_writes_a_recording(finished_demo):
    from conftest import rrd_entities

    workspace, report = finished_demo
    assert report.recording == str(workspace / "demo.rrd")
    entities = rrd_entities(workspace / "demo.rrd")
    assert "LineStrips2D:strips" in entities["/verify/pair/inliers"]
    assert "/reconstruction/0/points" in entities


@needs_rerun
def test_demo_cli_resumes_without_rendering_again(finished_demo):
    workspace, first = finished_demo
    images = sorted((workspace / "scene" / "images").iterdir())
    mtimes = [path.stat().st_mtime_ns for path in images]
    result = CliRunner().invoke(main, ["demo", str(workspace), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["run"]["extraction"]["extracted"] == 0
    assert summary["run"]["reconstruct"]["skipped"]
    assert summary["scores"]["registered_images"] == first.scores.registered_images
    assert summary["recording"] == str(workspace / "demo.1.rrd")  # the first one is kept
    assert [path.stat().st_mtime_ns for path in images] == mtimes


def test_arc_cameras_look_at_the_scene_centre():
    for view in arc_views(DemoOptions()):
        centre = -view.R.T @ view.t
        forward = view.R[2]
        to_target = [0.0, 0.0, 10.0] - centre
        assert forward @ to_target == pytest.approx(np.linalg.norm(to_target))

"""`amr batch DIR --map OUTDIR` (service/batch/map.py): the files it writes, its resume after a
kill, and its accuracy on real Kinect frames against their ground-truth poses."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DATA, requires_shared, write_sliding_scans

from amr.batch.map import run_map
from amr.geometry import invert
from amr.io import DepthCamera, read_point_cloud
from amr.options import RegistrationOptions

pytest.importorskip("open3d")

NUM_SCANS = 5
OPTIONS = RegistrationOptions(steps=1, hypotheses=1)
KINECT = SHARED_DATA / "7scenes_redkitchen_kinect_frames"


@pytest.fixture(scope="module")
def scan_dir(tmp_path_factory):
    return write_sliding_scans(tmp_path_factory.mktemp("map_scans"), seed=11, count=NUM_SCANS)


def test_a_killed_map_run_resumes_with_every_edge_once(shared_tiny_bundle, scan_dir, tmp_path):
    out = tmp_path / "map"
    command = [sys.executable, "-m", "amr.cli", "batch", str(scan_dir), "--map", str(out), "--bundle",
               str(shared_tiny_bundle.dir), "--steps", "1", "--hypotheses", "24", "--workers", "1", "--quiet"]
    run = subprocess.Popen(command, stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    pairs = out / "pairs.jsonl"
    deadline = time.monotonic() + 120
    while not (pairs.is_file() and len(pairs.read_text().splitlines()) >= 2):
        assert run.poll() is None and time.monotonic() < deadline, "the map run ended before it was killed"
        time.sleep(0.1)
    run.send_signal(signal.SIGKILL)
    run.wait(timeout=30)
    done_before = len(pairs.read_text().splitlines())
    assert done_before < NUM_SCANS * (NUM_SCANS - 1) // 2 and not (out / "poses.json").exists()

    summary = run_map(scan_dir, out, shared_tiny_bundle.dir, RegistrationOptions(steps=1, hypotheses=24))
    ids = [json.loads(line)["id"] for line in pairs.read_text().splitlines()]
    assert len(ids) == len(set(ids)) == NUM_SCANS * (NUM_SCANS - 1) // 2  # a folder of 5: every pair
    assert summary.batch[0]["skipped"] >= done_before - 1  # a line cut by the kill is redone
    poses = json.loads((out / "poses.json").read_text())
    assert list(poses["poses"]) == [f"scan_{i:02d}.npy" for i in range(NUM_SCANS)]
    assert np.allclose(poses["poses"]["scan_00.npy"], np.eye(4))  # the world is the first scan
    edges = [json.loads(line) for line in (out / "edges.jsonl").read_text().splitlines()]
    assert len(edges) == len(ids) and {e["fate"] for e in edges} <= {"kept", "pruned", "untrusted", "unconnected"}
    placed = [name for name, pose in poses["poses"].items() if pose is not None]
    assert len((out / "trajectory.kitti.txt").read_text().splitlines()) == len(placed)
    assert len((out / "trajectory.tum.txt").read_text().splitlines()) == len(placed) + 1  # and its header
    assert len(read_point_cloud(out / "map.ply")) > 100


def test_the_map_may_not_overwrite_the_scan_folder(shared_tiny_bundle, scan_dir):
    from amr.errors import OptionsError

    with pytest.raises(OptionsError, match="outside the scan folder"):
        run_map(scan_dir, scan_dir, shared_tiny_bundle.dir, OPTIONS)


@requires_shared
def test_kinect_frames_map_at_least_as_well_as_the_chain(tmp_path):
    """Six Kinect frames 8 apart (1/4 s; 40-80% overlap), every pair registered by the shipped
    bundle: the optimised positions are closer to the ground truth than the chained ones."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from map_accuracy import accuracy, ground_truth

    folder = tmp_path / "frames"
    folder.mkdir()
    names = [f"frame-{i:06d}.depth.png" for i in range(8, 56, 8)]
    for name in names:
        (folder / name).symlink_to(KINECT / "rgbd-frames" / name)
    camera = DepthCamera(585.0, 585.0, 320.0, 240.0, 1000.0)
    summary = run_map(folder, tmp_path / "map", options=RegistrationOptions(hypotheses=1), camera=camera)
    assert summary.unconnected == [] and summary.edges == 15 and summary.kept >= 12
    poses = json.loads((tmp_path / "map" / "poses.json").read_text())
    truth = ground_truth(names, KINECT / "rgbd-frames")
    optimised = accuracy([np.array(poses["poses"][n]) for n in names], truth)
    chained = accuracy([np.array(poses["chained_poses"][n]) for n in names], truth)
    assert optimised["ate_rmse"] <= chained["ate_rmse"] and optimised["ate_rmse"] < 0.02  # metres
    # the world frame is the first scan's: its pose is the identity, the others' the truth's
    assert np.allclose(poses["poses"][names[0]], np.eye(4))
    last = invert(truth[0]) @ truth[-1]
    assert np.linalg.norm(np.array(poses["poses"][names[-1]])[:3, 3] - last[:3, 3]) < 0.03

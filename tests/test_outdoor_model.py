"""The shipped outdoor chain (`models/outdoor`) on LiDAR sweeps: `amr register a.bin b.bin --model
outdoor` from a 180 degree yaw, on a sweep pair rendered here and on the real pair of ../shared."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import REPO_ROOT, SHARED_DATA, requires_shared

from amr.cli import main
from amr.export.data.synth.outdoor import generate_kitti_set
from amr.export.data.synth.outdoor_config import DriveConfig, LidarConfig, OutdoorConfig
from amr.geometry import invert, make_transform, relative_rotation_error, relative_translation_error
from amr.io.pairsets import load_pair_set
from amr.runtime.bundle import load_manifest

OUTDOOR = REPO_ROOT / "models" / "outdoor"


def _yaw(degrees: float) -> np.ndarray:
    angle = np.radians(degrees)
    return np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])


def _write_bin(path, points: np.ndarray) -> None:
    records = np.zeros((len(points), 4), dtype=np.float32)
    records[:, :3] = points
    records.tofile(path)


def _register_turned(tmp_path, src_points, tgt_points, truth, degrees: float) -> dict:
    """Turns the source by a yaw about its centroid, registers the .bin files with the outdoor
    model and returns the CLI's JSON with its errors against the turned ground truth."""
    centroid = src_points.mean(axis=0)
    turn = make_transform(_yaw(degrees), centroid - _yaw(degrees) @ centroid)
    turned = src_points @ turn[:3, :3].T + turn[:3, 3]
    _write_bin(tmp_path / "a.bin", turned)
    _write_bin(tmp_path / "b.bin", tgt_points)
    np.savetxt(tmp_path / "gt.txt", truth @ invert(turn))
    out = tmp_path / "result.json"
    code = main(["register", str(tmp_path / "a.bin"), str(tmp_path / "b.bin"), "--model", "outdoor",
                 "--gt", str(tmp_path / "gt.txt"), "--out", str(out)])
    assert code == 0
    return json.loads(out.read_text())


def test_the_outdoor_bundle_is_shipped_at_the_lidar_reference_voxel():
    manifest = load_manifest(OUTDOOR)
    assert manifest.name == "outdoor" and manifest.reference_voxel == 0.5
    assert manifest.default_steps == 2  # the paper's two refinement steps on KITTI


def test_register_bin_sweeps_with_the_outdoor_model_from_a_180_degree_yaw(tmp_path):
    config = OutdoorConfig(lidar=LidarConfig(horizontal_resolution_deg=0.4), drive=DriveConfig(length=40.0))
    generate_kitti_set(tmp_path / "kitti", "test", 1, 7, config, pair_sweeps_only=True)
    pair = load_pair_set(tmp_path / "kitti").pairs[0]
    result = _register_turned(tmp_path, pair.load_source(), pair.load_target(), pair.T_target_source, 180.0)
    # automatic scale reads the sweeps in metres at the model's 0.5 m, not as a room
    assert result["scale"]["strategy"] == "auto-units" and result["scale"]["voxel_size"] == pytest.approx(0.5)
    assert result["error_vs_gt"]["rre_deg"] < 1.0 and result["error_vs_gt"]["rte"] < 0.3
    truth = np.loadtxt(tmp_path / "gt.txt")
    estimate = np.array(result["transform"])
    assert relative_rotation_error(estimate, truth) == pytest.approx(result["error_vs_gt"]["rre_deg"])
    assert relative_translation_error(estimate, truth) == pytest.approx(result["error_vs_gt"]["rte"])


@requires_shared
def test_the_real_lidar_pair_registers_from_a_180_degree_yaw(tmp_path):
    pair = load_pair_set(SHARED_DATA / "lidar_pair_small_gicp").pairs[0]
    result = _register_turned(tmp_path, pair.load_source(), pair.load_target(), pair.T_target_source, 180.0)
    assert result["error_vs_gt"]["rre_deg"] < 5.0 and result["error_vs_gt"]["rte"] < 2.0  # KITTI's success

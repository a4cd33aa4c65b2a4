"""Levelling: the up direction of a LiDAR sweep from its ground, and a model that levels clouds
(`Manifest.level_clouds`) turning tilted scans upright with the transform still in their frames."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from amr.export.data.synth.lidar import render_sweep
from amr.export.data.synth.outdoor import plan_sequence
from amr.export.data.synth.outdoor_config import DriveConfig, LidarConfig, OutdoorConfig
from amr.geometry import grid_subsample, random_rotation
from amr.geometry.levelling import estimate_up
from amr.runtime.bundle import load_manifest, seal_bundle, write_manifest
from amr.runtime.runtime import LEVEL_TOLERANCE_DEG, RegistrationOptions, Runtime


@pytest.fixture(scope="module")
def sweep() -> np.ndarray:
    """(N, 3) one synthetic 64-beam sweep of a street, in the sensor frame (z up), on a 0.5 m grid."""
    config = OutdoorConfig(lidar=LidarConfig(horizontal_resolution_deg=0.8), drive=DriveConfig(length=30.0))
    scene, route, _ = plan_sequence("val", 3, 0, config)
    sweep = render_sweep(scene.mesh.raycasting_scene(), scene.mesh, route.poses[0], np.random.default_rng(0),
                         config.lidar)
    return grid_subsample(np.asarray(sweep.points, dtype=np.float64), 0.5)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def test_the_up_direction_of_a_sweep_comes_from_its_ground_in_any_orientation(sweep):
    upright = estimate_up(sweep)
    assert upright is not None and upright.tilt_deg < 1.5 and upright.support > 0.3
    rng = np.random.default_rng(5)
    for _ in range(6):
        rotation = random_rotation(rng, 180.0)
        turned = estimate_up(sweep @ rotation.T)
        # the sign too: up, not down, although a plane's normal has none
        assert _angle_deg(turned.up, rotation @ [0.0, 0.0, 1.0]) < 1.5
        level = turned.levelling_rotation()
        assert _angle_deg(level @ turned.up, np.array([0.0, 0.0, 1.0])) < 1e-6
    upside_down = estimate_up(sweep * [1.0, -1.0, -1.0])
    assert upside_down.tilt_deg > 178.5
    assert _angle_deg(upside_down.levelling_rotation() @ upside_down.up, np.array([0.0, 0.0, 1.0])) < 1e-6


def test_a_cloud_without_a_dominant_surface_gets_no_estimate():
    blob = np.random.default_rng(0).normal(size=(4000, 3))
    assert estimate_up(blob) is None
    assert estimate_up(blob[:20]) is None


@pytest.fixture
def tiny_bundle(shared_tiny_bundle):
    return shared_tiny_bundle


def test_a_levelling_model_turns_a_tilted_scan_upright_and_answers_in_its_frame(tiny_bundle, sweep, tmp_path):
    copy = tmp_path / "levelling"
    shutil.copytree(tiny_bundle.dir, copy)
    write_manifest(copy, dataclasses.replace(load_manifest(copy), level_clouds=True))
    seal_bundle(copy)
    levelling, plain = Runtime.load(copy), Runtime.load(tiny_bundle.dir)
    tilt = np.radians(30.0)
    tilted = sweep @ np.array([[1.0, 0.0, 0.0], [0.0, np.cos(tilt), -np.sin(tilt)], [0.0, np.sin(tilt), np.cos(tilt)]]).T
    # the upright sweep is read as it is, bit for bit the plain model's encoding
    upright = levelling.encode(sweep, 0.5)
    assert upright.frame.rotation is None and upright.tilt_deg < LEVEL_TOLERANCE_DEG
    assert np.array_equal(upright.feats_c, plain.encode(sweep, 0.5).feats_c)
    turned = levelling.encode(tilted, 0.5)
    assert turned.tilt_deg == pytest.approx(30.0, abs=1.5)
    # in the model frame the tilted sweep stands as upright as the upright one
    up_model = estimate_up(turned.frame.to_model(tilted) / turned.frame.scale)
    assert up_model.tilt_deg < 1.5
    result = levelling.register(tilted, sweep, RegistrationOptions(voxel_size=0.5, steps=0, hypotheses=1))
    assert result.levelling == {"source_tilt_deg": pytest.approx(30.0, abs=1.5),
                                "target_tilt_deg": pytest.approx(upright.tilt_deg),
                                "source_levelled": True, "target_levelled": False}
    assert result.transform.shape == (4, 4) and np.isclose(np.linalg.det(result.transform[:3, :3]), 1.0)
    assert plain.register(tilted, sweep, RegistrationOptions(voxel_size=0.5, steps=0, hypotheses=1)).levelling is None

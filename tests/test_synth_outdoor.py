"""The outdoor generator (export/data/synth, `amr synth --domain outdoor`): the LiDAR model, the KITTI layout, seeds.

Sensor tests ray-cast small hand-built scenes (a ground slab and walls) at a
coarse azimuth step; the generation tests use small towns, short drives and
1.5 deg azimuth steps so the file stays fast. The indoor test pins the output
of one small indoor generation to its hash from before the outdoor code was
added (numpy 2.4.6, open3d 0.20.0 on this machine).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from amr.export.data.synth import cli
from amr.export.data.synth.benchmarks import BENCHMARKS
from amr.export.data.synth.config import (
    FragmentConfig,
    PairConfig,
    SensorConfig,
    SynthConfig,
    TrajectoryConfig,
)
from amr.export.data.synth.generate import generate_pair_set
from amr.export.data.synth.kitti import (
    TR,
    camera_poses,
    sweep_path,
    write_sequence_index,
    write_sweep,
)
from amr.export.data.synth.lidar import beam_elevations, box_entry, render_sweep
from amr.export.data.synth.mesh import MeshBuilder, rot_z
from amr.export.data.synth.outdoor import frame_pairs, generate_kitti_set, plan_sequence
from amr.export.data.synth.outdoor_config import (
    DriveConfig,
    LidarConfig,
    OutdoorConfig,
    StreetConfig,
)
from amr.geometry import invert, make_transform
from amr.io.pairsets import (
    KITTI_MIN_DISTANCE_M,
    kitti_distance_pairs,
    load_pair_set,
    read_kitti_poses,
)

FAST = LidarConfig(horizontal_resolution_deg=1.0)
SENSOR = make_transform(np.eye(3), [0.0, 0.0, 1.73])  # on the ground slab's top (z = 0), facing +x
SMALL = OutdoorConfig(
    lidar=LidarConfig(horizontal_resolution_deg=1.5),
    street=StreetConfig(streets=(2, 2), block_length=(45.0, 55.0), margin=(20.0, 25.0)),
    drive=DriveConfig(length=60.0),
)


def _scene(*boxes):
    """A 800 m ground slab (top at z = 0) and axis-aligned boxes (lo, hi): (mesh, raycaster)."""
    b = MeshBuilder()
    b.box_between((-400.0, -400.0, -1.0), (400.0, 400.0, 0.0))
    for lo, hi in boxes:
        b.box_between(lo, hi)
    mesh = b.build()
    return mesh, mesh.raycasting_scene()


def _sweep(mesh, raycaster, cfg=FAST, seed=0):
    return render_sweep(raycaster, mesh, SENSOR, np.random.default_rng(seed), cfg)


def _elevations_deg(points):
    return np.rad2deg(np.arcsin(points[:, 2] / np.linalg.norm(points, axis=1)))


# ------------------------------------------------------------------ sensor


def test_sweep_has_64_rings_at_the_hdl64_elevations():
    b = MeshBuilder()
    b.box_between((-400.0, -400.0, -1.0), (400.0, 400.0, 0.0))
    b.cylinder((0.0, 0.0, -1.0), 30.0, 40.0, segments=64, caps=False)  # a round wall 30 m away
    mesh = b.build()
    sweep = _sweep(mesh, mesh.raycasting_scene())
    el = np.sort(_elevations_deg(sweep.points.astype(np.float64)))
    groups = np.split(el, np.flatnonzero(np.diff(el) > 0.1) + 1)
    assert len(groups) == 64
    expected = beam_elevations(FAST)
    assert expected[0] == pytest.approx(2.0) and expected[-1] == pytest.approx(-24.8)
    np.testing.assert_allclose(sorted(g.mean() for g in groups), np.sort(expected), atol=0.01)
    assert len(np.unique(sweep.ring)) == 64
    # every return of a ring lies at that laser's elevation
    np.testing.assert_allclose(_elevations_deg(sweep.points.astype(np.float64)), expected[sweep.ring], atol=0.01)


def test_no_return_beyond_the_range_limit():
    mesh, rc = _scene()  # flat ground: the beams just below the horizon reach it at 99 m (-1.0 deg), 148 m, ...
    for max_range in (80.0, 100.0, 120.0):
        sweep = _sweep(mesh, rc, replace(FAST, max_range=max_range))
        assert np.linalg.norm(sweep.points, axis=1).max() <= max_range + 1e-4
    far = _sweep(mesh, rc, replace(FAST, max_range=120.0))
    assert np.any(np.linalg.norm(far.points, axis=1) > 90.0)  # the -1.0 deg ring, beyond 80 m
    near = _sweep(mesh, rc, replace(FAST, max_range=80.0))
    assert len(np.unique(near.ring)) < len(np.unique(far.ring))


def test_no_return_inside_the_minimum_range_and_none_through_the_car():
    wall = ((-5.0, 2.0, 0.0), (5.0, 2.3, 4.0))  # a wall 2 m to the left of the sensor
    mesh, rc = _scene(wall)
    sweep = _sweep(mesh, rc)
    assert np.linalg.norm(sweep.points, axis=1).min() >= FAST.min_range - 1e-4
    dirs = sweep.points / np.linalg.norm(sweep.points, axis=1, keepdims=True)
    for box in FAST.ego_boxes:  # no returned ray passes through the own car
        assert np.all(box_entry(dirs.astype(np.float64), box) > np.linalg.norm(sweep.points, axis=1) - 1e-3)
    bare = _sweep(mesh, rc, replace(FAST, min_range=0.5, ego_boxes=()))
    assert np.any(np.linalg.norm(bare.points, axis=1) < 2.5)  # the wall is there: the limit removed it
    # the car's shadow: with the car, fewer rays reach the near ground
    assert len(sweep.points) < len(bare.points)


def test_a_near_wall_hides_the_far_wall_behind_it():
    near = ((10.0, -3.0, -0.5), (10.3, 3.0, 8.0))
    far = ((20.0, -15.0, -0.5), (20.3, 15.0, 15.0))
    mesh, rc = _scene(near, far)
    pts = _sweep(mesh, rc).points.astype(np.float64)
    slope = np.abs(pts[:, 1]) / np.maximum(pts[:, 0], 1e-6)
    on_far = pts[:, 0] > 15.0
    on_near = (pts[:, 0] > 9.5) & (pts[:, 0] < 10.6) & (pts[:, 2] > -1.6)  # on the wall, not the ground
    assert on_near.sum() > 50 and np.all(slope[on_near] <= 3.0 / 10.0 + 0.01)
    assert np.sum(on_far & (slope > 0.32)) > 50  # the far wall is seen beside the near one
    assert not np.any(on_far & (slope < 3.0 / 10.3 - 0.01))  # and never through it


def test_range_noise_is_about_2_cm_along_the_ray():
    mesh, rc = _scene(((20.0, -15.0, -0.5), (20.3, 15.0, 15.0)))
    cfg = replace(FAST, horizontal_resolution_deg=0.2, dropout=0.0, dropout_far=0.0)
    pts = _sweep(mesh, rc, cfg).points.astype(np.float64)
    pts = pts[(pts[:, 0] > 15.0) & (np.abs(pts[:, 1]) < 0.2 * pts[:, 0]) & (pts[:, 2] > -1.5)]  # on the wall
    r = np.linalg.norm(pts, axis=1)
    residual = r - 20.0 * r / pts[:, 0]  # measured range minus the true range along the same ray
    assert len(pts) > 2000
    assert abs(residual.mean()) < 0.003
    assert residual.std() == pytest.approx(cfg.range_noise_m, rel=0.15)


# ---------------------------------------------------------- KITTI layout


def test_kitti_writer_and_the_projects_reader_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    n = 30
    yaw = np.cumsum(rng.normal(0.0, 0.05, n))
    steps = rng.uniform(1.0, 2.0, n)
    xy = np.cumsum(np.stack([steps * np.cos(yaw), steps * np.sin(yaw)], 1), axis=0)
    sensor = np.stack([make_transform(rot_z(a), [x, y, 1.73 + 0.01 * k]) for k, (a, (x, y)) in
                       enumerate(zip(yaw, xy, strict=True))])
    records = [rng.normal(0.0, 20.0, (int(rng.integers(100, 300)), 4)).astype(np.float32) for _ in range(n)]
    for k, rec in enumerate(records):
        write_sweep(sweep_path(tmp_path, "00", k), rec)
    written = write_sequence_index(tmp_path, "00", sensor)

    poses = read_kitti_poses(tmp_path / "poses" / "00.txt")
    np.testing.assert_array_equal(poses[0], np.eye(4))
    np.testing.assert_allclose(poses, written, atol=1e-9)
    np.testing.assert_allclose(poses, camera_poses(sensor), atol=1e-9)
    assert "Tr:" in (tmp_path / "sequences" / "00" / "calib.txt").read_text()

    pair_set = load_pair_set(tmp_path)
    assert pair_set.kind == "kitti"
    expected = kitti_distance_pairs(camera_poses(sensor))
    assert [(p.meta["frame_source"], p.meta["frame_target"]) for p in pair_set] == expected
    assert len(pair_set) >= 3
    for pair in pair_set:
        i, j = pair.meta["frame_source"], pair.meta["frame_target"]
        assert pair.meta["distance_m"] >= KITTI_MIN_DISTANCE_M
        np.testing.assert_array_equal(pair.load_source(), records[i][:, :3].astype(np.float64))
        np.testing.assert_array_equal(pair.load_target(), records[j][:, :3].astype(np.float64))
        # velodyne-to-velodyne ground truth through Tr and the camera-0 poses
        np.testing.assert_allclose(pair.T_target_source, invert(sensor[j]) @ sensor[i], atol=1e-9)
        assert pair.meta["distance_m"] == pytest.approx(
            np.linalg.norm((sensor[j] @ invert(TR))[:3, 3] - (sensor[i] @ invert(TR))[:3, 3]), abs=1e-6)


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def small_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("outdoor")
    runs = {name: generate_kitti_set(root / name, "val", 4, seed, SMALL)
            for name, seed in (("a", 11), ("b", 11), ("other", 12))}
    return root, runs


def test_generated_set_reads_as_kitti_with_pairs_at_least_10_m_apart(small_sets):
    root, runs = small_sets
    assert runs["a"].pairs == 4
    pair_set = load_pair_set(root / "a")
    assert pair_set.kind == "kitti" and len(pair_set) == 4
    manifest = json.loads((root / "a" / "synth.json").read_text())
    listed = [(e["sequence"], i, j) for e in manifest["sequences"] for i, j, _ in e["pairs"]]
    assert [(p.meta["sequence"], p.meta["frame_source"], p.meta["frame_target"]) for p in pair_set] == listed
    for pair in pair_set:
        assert pair.meta["distance_m"] >= KITTI_MIN_DISTANCE_M
        assert pair.meta["distance_m"] < 14.0  # the first frame past 10 m, frames 1-2 m apart
        src, tgt = pair.load_source(), pair.load_target()
        assert src.shape[1] == 3 and len(src) > 3000
        T = pair.T_target_source
        tree = cKDTree(tgt)
        above = src[src[:, 2] > -1.0]  # off the road (which is flat enough to fit under any small shift)

        def share_near(X, above=above, tree=tree):
            return np.mean(tree.query(above @ X[:3, :3].T + X[:3, 3])[0] < 0.2)

        off = make_transform(np.eye(3), [0.5, 0.5, 0.0]) @ T
        assert share_near(T) > 3.0 * share_near(off)  # the ground truth aligns the scans, 0.7 m off it does not


def test_same_seed_gives_identical_files_and_another_seed_others(small_sets):
    root, _ = small_sets
    a, b, other = (_tree_bytes(root / n) for n in ("a", "b", "other"))
    assert a.keys() == b.keys() and any(k.endswith(".bin") for k in a)
    assert all(a[k] == b[k] for k in a)
    assert a["poses/00.txt"] != other["poses/00.txt"]


def test_a_sequence_cut_short_keeps_the_same_first_frames(small_sets, tmp_path):
    root, runs = small_sets
    short = generate_kitti_set(tmp_path, "val", 2, 11, SMALL)
    assert short.pairs == 2 and short.frames < runs["a"].frames
    full, cut = _tree_bytes(root / "a"), _tree_bytes(tmp_path)
    sweeps = [k for k in cut if k.endswith(".bin")]
    assert sweeps and all(cut[k] == full[k] for k in sweeps)
    assert full["poses/00.txt"].startswith(cut["poses/00.txt"])


def test_pair_sweeps_only_writes_the_paired_frames_as_a_full_run_does(small_sets, tmp_path):
    root, runs = small_sets
    sparse = generate_kitti_set(tmp_path, "val", 4, 11, SMALL, pair_sweeps_only=True)
    full, part = _tree_bytes(root / "a"), _tree_bytes(tmp_path)
    sweeps = [k for k in part if k.endswith(".bin")]
    assert sparse.frames == len(sweeps) == 8 < runs["a"].frames  # 4 pairs, not chained
    assert all(part[k] == full[k] for k in sweeps) and part["poses/00.txt"] == full["poses/00.txt"]
    assert [p.id for p in load_pair_set(tmp_path)] == [p.id for p in load_pair_set(root / "a")]


def test_drive_keeps_to_the_streets_1_to_2_m_a_frame():
    scene, route, _ = plan_sequence("val", 11, 0, SMALL)
    pairs = frame_pairs(route.poses)
    assert pairs and all(j > i for i, j in pairs)
    steps = np.linalg.norm(np.diff(route.poses[:, :3, 3], axis=0), axis=1)
    assert steps.min() > 0.3 and steps.max() < 2.3
    # the sensor stays about 1.73 m over the road, inside the scene
    xy = route.poses[:, :2, 3]
    heights = route.poses[:, 2, 3] - scene.ground.height(xy[:, 0], xy[:, 1])
    np.testing.assert_allclose(heights, SMALL.lidar.height, atol=0.02)
    on_road = np.zeros(len(xy), dtype=bool)
    for axis, streets in enumerate(scene.streets):
        for street in streets:
            on_road |= np.abs(xy[:, axis] - street.c) < street.width / 2 - 1.0
    assert on_road.all()


# ------------------------------------------------------------------- CLI


def test_cli_outdoor_writes_a_kitti_folder_and_refuses_bad_options(tmp_path, capsys):
    out = tmp_path / "kitti"
    args = ["--domain", "outdoor", "--out", str(out), "--split", "val", "--seed", "11", "--pairs", "2",
            "--h-res", "2", "--length", "40", "--quiet"]
    assert cli.main(args) == 0
    assert len(load_pair_set(out)) == 2
    assert cli.main(["--out", str(tmp_path / "x"), "--h-res", "0.4"]) == 2  # an outdoor option, indoor run
    assert cli.main(["--domain", "outdoor", "--out", str(tmp_path / "x"), "--max-range", "300"]) == 2
    assert cli.main(["benchmark", "synth-kitti", "--domain", "indoor", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()
    assert cli.main(args) == 2  # the folder holds sequences already: refused, untouched
    assert "not empty" in capsys.readouterr().err
    with pytest.raises(FileExistsError):
        generate_kitti_set(out, "val", 1, 0, SMALL)
    assert len(load_pair_set(out)) == 2
    capsys.readouterr()


def test_synth_kitti_benchmark_is_fixed_and_outside_the_indoor_all():
    spec = BENCHMARKS["synth-kitti"]
    assert spec.domain == "outdoor" and spec.pairs == {"test": 200, "val": 100} and spec.seed == 2001
    indoor_all = sorted(n for n, s in BENCHMARKS.items() if s.in_all and s.domain == "indoor")
    assert indoor_all == ["synth-lomatch", "synth-match"]
    assert all(s.domain == "indoor" for n, s in BENCHMARKS.items() if n != "synth-kitti")


# ----------------------------------------------------------------- indoor

INDOOR_SMALL = SynthConfig(
    sensor=SensorConfig(width=48, height=36),
    trajectory=TrajectoryConfig(duration=20.0, walks=1),
    fragment=FragmentConfig(frames=4, per_scene=4, min_points=400, tsdf_voxel=0.03, tsdf_truncation=0.09),
    pairs=PairConfig(bins=2, max_per_scene_bin=2, max_scenes_factor=2.0),
)
# every file of generate_pair_set(out, "val", 3, 5, 0.1, 0.9, config=INDOOR_SMALL), hashed before the
# outdoor code was added (commit 497f93e), with the libraries it was made with: other versions of
# numpy's random streams or open3d's meshing and ray casting give other (equally valid) files
INDOOR_SHA256 = "465f9ed9de5826612387a200844138d443ee5dbd1f022b15cbceab2f73caf5b1"
INDOOR_HASHED_WITH = {"numpy": "2.4.6", "open3d": "0.20.0"}


def test_indoor_generation_is_unchanged(tmp_path):
    from importlib.metadata import PackageNotFoundError, version

    def installed(name: str) -> str | None:
        for distribution in (name, f"{name}-cpu"):
            try:
                return version(distribution)
            except PackageNotFoundError:
                continue
        return None

    found = {name: installed(name) for name in INDOOR_HASHED_WITH}
    if found != INDOOR_HASHED_WITH:
        pytest.skip(f"the indoor hash was taken with {INDOOR_HASHED_WITH}; this environment has {found}")
    summary = generate_pair_set(tmp_path, "val", 3, 5, 0.1, 0.9, config=INDOOR_SMALL)
    assert summary.pairs == 3
    digest = hashlib.sha256()
    for name, data in _tree_bytes(tmp_path).items():
        digest.update(name.encode())
        digest.update(data)
    assert digest.hexdigest() == INDOOR_SHA256


def test_domain_indoor_writes_what_no_domain_writes(tmp_path):
    base = ["--split", "val", "--pairs", "2", "--seed", "3", "--quiet"]
    plain, indoor = tmp_path / "plain", tmp_path / "indoor"
    assert cli.main(["--out", str(plain), *base]) == 0
    assert cli.main(["--out", str(indoor), *base, "--domain", "indoor"]) == 0
    plain_files, indoor_files = _tree_bytes(plain), _tree_bytes(indoor)
    assert plain_files and plain_files == indoor_files

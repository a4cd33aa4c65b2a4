"""Evaluation pair sets: pairs.json, 3DMatch and KITTI layouts (amr.io.pairsets)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DATA, requires_shared
from scipy.spatial import cKDTree

from amr.io import (
    CONVENTION,
    Pair,
    kitti_distance_pairs,
    load_pair_set,
    load_pair_sets,
    read_point_cloud,
    save_cloud_npy,
    write_pair_set,
    write_point_cloud,
)

FIXTURES = Path(__file__).parent / "fixtures"
THREEDMATCH = FIXTURES / "threedmatch_tiny"
KITTI = FIXTURES / "kitti_tiny"
SEVEN_SCENES = SHARED_DATA / "7scenes_redkitchen_kinect_frames"
LANDMARKS = 24  # leading points shared by every KITTI fixture scan, see make_fixtures.py


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def twin_fraction(source: np.ndarray, target: np.ndarray, transform: np.ndarray) -> float:
    """Fraction of moved source points that land on a target point (float32 exactness)."""
    distances, _ = cKDTree(target).query(apply(transform, source))
    return float(np.mean(distances < 1e-4))


def random_transform(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    transform = np.eye(4)
    transform[:3, :3] = q * np.sign(np.linalg.det(q))
    transform[:3, 3] = rng.normal(size=3)
    return transform


# ------------------------------------------------------------------- 3DMatch


def test_threedmatch_fixture_pairs_and_convention():
    pair_set = load_pair_set(THREEDMATCH)
    assert pair_set.kind == "3dmatch" and pair_set.name == "threedmatch_tiny"
    assert [p.id for p in pair_set] == [
        "threedmatch_tiny/1_to_0",
        "threedmatch_tiny/2_to_0",
        "threedmatch_tiny/2_to_1",
    ]
    first = pair_set.pairs[0]
    # gt.log "0 1 n": source is fragment j = 1, target fragment i = 0.
    assert first.source.name == "cloud_bin_1.ply" and first.target.name == "cloud_bin_0.ply"
    assert first.meta == {"fragment_source": 1, "fragment_target": 0, "n_fragments": 3}
    assert [p.overlap for p in pair_set] == pytest.approx([0.389447, 0.068889, 0.608889])
    # Same set through the gt.log path.
    assert len(load_pair_set(THREEDMATCH / "gt.log")) == 3


def test_threedmatch_ground_truth_aligns_the_fragments():
    for pair in load_pair_set(THREEDMATCH):
        source, target = pair.load_source(), pair.load_target()
        assert 300 <= len(source) <= 500 and 300 <= len(target) <= 500
        # Every source point in the overlap has its twin in the target.
        assert twin_fraction(source, target, pair.T_target_source) == pytest.approx(
            pair.overlap, abs=1e-6
        )
        # The reverse convention, or none, aligns nothing.
        assert twin_fraction(source, target, np.linalg.inv(pair.T_target_source)) == 0.0
        assert twin_fraction(source, target, np.eye(4)) == 0.0


def test_threedmatch_without_overlap_file_and_bad_overlap(tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(THREEDMATCH, scene)
    (scene / "gt_overlap.log").unlink()
    assert [p.overlap for p in load_pair_set(scene)] == [None, None, None]
    (scene / "gt_overlap.log").write_text("0 1 38.9\n")
    with pytest.raises(ValueError, match=r"gt_overlap.log: line 1: overlap 38.9 is not a fraction"):
        load_pair_set(scene)


def test_threedmatch_missing_fragment_is_named(tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(THREEDMATCH, scene)
    (scene / "cloud_bin_2.ply").unlink()
    with pytest.raises(
        FileNotFoundError, match=r"2_to_0' source file not found: .*cloud_bin_2.ply"
    ):
        load_pair_set(scene)


def test_gt_log_with_a_cut_record(tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(THREEDMATCH, scene)
    lines = (scene / "gt.log").read_text().splitlines()
    (scene / "gt.log").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(ValueError, match="14 non-blank lines, expected 5 per pair"):
        load_pair_set(scene)


# --------------------------------------------------------------------- KITTI


def test_kitti_fixture_pairs_follow_the_10m_rule():
    pair_set = load_pair_set(KITTI)
    assert pair_set.kind == "kitti"
    frames = [
        (p.meta["sequence"], p.meta["frame_source"], p.meta["frame_target"]) for p in pair_set
    ]
    # Centres at z = 0, 5, 10.5, 13, 24 m: 0 pairs with 2 (10.5 m, 1 is only 5 m
    # away), the search restarts at 3, which pairs with 4 (11 m).
    assert frames == [("08", 0, 2), ("08", 3, 4)]
    assert all(p.meta["distance_m"] >= 10.0 for p in pair_set)
    assert pair_set.pairs[0].source.name == "000000.bin"
    assert pair_set.pairs[0].target.name == "000002.bin"


def test_kitti_ground_truth_maps_landmarks_exactly():
    for pair in load_pair_set(KITTI):
        source, target = pair.load_source(), pair.load_target()
        assert source.shape == (200, 3)
        moved = apply(pair.T_target_source, source[:LANDMARKS])
        np.testing.assert_allclose(moved, target[:LANDMARKS], atol=1e-3)
        # The wrong direction does not.
        wrong = apply(np.linalg.inv(pair.T_target_source), source[:LANDMARKS])
        assert np.abs(wrong - target[:LANDMARKS]).max() > 1.0


def test_kitti_calibration_is_applied(tmp_path):
    root = tmp_path / "kitti"
    shutil.copytree(KITTI, root)
    (root / "sequences" / "08" / "calib.txt").unlink()
    # Identity Tr: the transform is then that of camera frames, wrong for velodyne points.
    pair = load_pair_set(root).pairs[0]
    source, target = pair.load_source(), pair.load_target()
    error = np.abs(apply(pair.T_target_source, source[:LANDMARKS]) - target[:LANDMARKS]).max()
    assert error > 1.0


def test_kitti_pairs_txt_replaces_the_rule(tmp_path):
    root = tmp_path / "kitti"
    shutil.copytree(KITTI, root)
    (root / "pairs.txt").write_text("# seq i j\n8 0 4\n08 1 3\n")
    pairs = load_pair_set(root).pairs
    assert [p.id for p in pairs] == ["08/000000_to_000004", "08/000001_to_000003"]
    source, target = pairs[0].load_source(), pairs[0].load_target()
    moved = apply(pairs[0].T_target_source, source[:LANDMARKS])
    np.testing.assert_allclose(moved, target[:LANDMARKS], atol=1e-3)
    (root / "pairs.txt").write_text("08 0 9\n")
    with pytest.raises(ValueError, match=r"pair \(0, 9\) is outside its 5 poses"):
        load_pair_set(root)


def test_kitti_distance_rule_moves_on_when_no_frame_is_far_enough():
    def poses_at(z_values):
        poses = np.tile(np.eye(4), (len(z_values), 1, 1))
        poses[:, 2, 3] = z_values
        return poses

    # From frame 0 (z=0) nothing is 10 m away; from frame 1 (z=-6), frame 3 (z=4) is.
    assert kitti_distance_pairs(poses_at([0.0, -6.0, 3.0, 4.0, 5.0])) == [(1, 3)]
    assert kitti_distance_pairs(poses_at(np.arange(0.0, 50.0, 2.5))) == [
        (0, 4),
        (5, 9),
        (10, 14),
        (15, 19),
    ]
    assert kitti_distance_pairs(poses_at([0.0])) == []


# ---------------------------------------------------------------- pairs.json


@requires_shared
def test_real_seven_scenes_pairs_json():
    pair_set = load_pair_set(SEVEN_SCENES)
    assert pair_set.kind == "pairs_json" and len(pair_set) == 4
    assert pair_set.name == "7scenes_redkitchen_rgbd_3dmatch_toolbox"
    assert pair_set.pairs[0].id == "frame8_to_frame57"
    assert pair_set.pairs[0].source == SEVEN_SCENES / "npy" / "frame-000008.npy"
    for pair in pair_set:
        rotation = pair.T_target_source[:3, :3]
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-4)
        assert pair.overlap is None and "metrics" in pair.meta and "gt_origin" in pair.meta
    # The same file addressed directly.
    assert len(load_pair_set(SEVEN_SCENES / "pairs.json")) == 4


def test_write_then_load_pair_set(tmp_path):
    rng = np.random.default_rng(3)
    cloud = rng.normal(size=(50, 3))
    transform = random_transform(5)
    source = save_cloud_npy(tmp_path, "clouds/a.npy", cloud)
    target = save_cloud_npy(tmp_path, Path("clouds") / "b.npy", apply(transform, cloud))
    assert (source, target) == ("clouds/a.npy", "clouds/b.npy")
    assert np.load(tmp_path / source).dtype == np.float32
    written = write_pair_set(
        tmp_path,
        [
            {
                "id": "a_to_b",
                "source": source,
                "target": tmp_path / target,
                "T_target_source": transform,
                "overlap": 0.75,
                "room": np.int64(2),
                "noise": [0.01],
            },
            {
                "id": "b_to_a",
                "source": target,
                "target": source,
                "T_target_source": np.linalg.inv(transform).tolist(),
            },
        ],  # fmt: skip
        name="synthetic_test",
    )
    assert written == tmp_path / "pairs.json"
    document = json.loads(written.read_text())
    assert document["set"] == "synthetic_test" and document["convention"] == CONVENTION
    assert document["pairs"][0]["target"] == "clouds/b.npy"  # made relative to root
    assert "overlap" not in document["pairs"][1]

    pair_set = load_pair_set(tmp_path)
    assert pair_set.name == "synthetic_test" and [p.id for p in pair_set] == ["a_to_b", "b_to_a"]
    first = pair_set.pairs[0]
    assert first.overlap == 0.75 and first.meta == {"room": 2, "noise": [0.01]}
    np.testing.assert_allclose(first.T_target_source, transform, atol=1e-15)
    moved = apply(first.T_target_source, first.load_source())
    np.testing.assert_allclose(moved, first.load_target(), atol=1e-5)


def test_write_pair_set_rejects_bad_input(tmp_path):
    good = {"id": "p", "source": "a.npy", "target": "b.npy", "T_target_source": np.eye(4)}
    with pytest.raises(ValueError, match=r"duplicate pair ids \['p'\]"):
        write_pair_set(tmp_path, [good, good], name="x")
    with pytest.raises(ValueError, match=r"shape \(3, 4\)"):
        write_pair_set(tmp_path, [{**good, "T_target_source": np.eye(4)[:3]}], name="x")
    with pytest.raises(ValueError, match="not a proper rotation"):
        write_pair_set(tmp_path, [{**good, "T_target_source": np.diag([2.0, 1, 1, 1])}], name="x")
    with pytest.raises(ValueError, match="is not under"):
        write_pair_set(tmp_path / "set", [{**good, "source": tmp_path / "a.npy"}], name="x")
    with pytest.raises(ValueError, match="lacks T_target_source"):
        write_pair_set(tmp_path, [{"id": "p", "source": "a", "target": "b"}], name="x")
    assert not (tmp_path / "pairs.json").exists()


def test_load_pair_sets_concatenates_and_refuses_shared_ids(tmp_path):
    cloud = np.random.default_rng(4).normal(size=(30, 3))
    for name, ids in (("one", ["a", "b"]), ("two", ["c"]), ("clash", ["b"])):
        root = tmp_path / name
        source = save_cloud_npy(root, "s.npy", cloud)
        write_pair_set(root, [{"id": i, "source": source, "target": source, "T_target_source": np.eye(4)}
                              for i in ids], name=name)
    single = load_pair_sets([tmp_path / "one"])
    assert single.name == "one" and [p.id for p in single] == ["a", "b"]
    merged = load_pair_sets([tmp_path / "one", tmp_path / "two" / "pairs.json", THREEDMATCH])
    threedmatch = load_pair_set(THREEDMATCH)
    assert merged.name == f"one+two+{threedmatch.name}" and merged.kind == "mixed"
    assert [p.id for p in merged] == ["a", "b", "c"] + [p.id for p in threedmatch]
    # Each pair keeps its own set's files.
    assert merged.pairs[2].source == tmp_path / "two" / "s.npy" and merged.pairs[3].source == threedmatch.pairs[0].source
    assert load_pair_sets([tmp_path / "one", tmp_path / "two"]).kind == "pairs_json"
    with pytest.raises(ValueError, match="pair id 'b' appears twice"):
        load_pair_sets([tmp_path / "one", tmp_path / "clash"])
    with pytest.raises(ValueError, match="no pair set given"):
        load_pair_sets([])


def test_pairs_json_errors_name_the_pair(tmp_path):
    save_cloud_npy(tmp_path, "a.npy", np.random.default_rng(0).normal(size=(10, 3)))
    entry = {
        "id": "p1",
        "source": "a.npy",
        "target": "missing.npy",
        "T_target_source": np.eye(4).tolist(),
    }
    (tmp_path / "pairs.json").write_text(json.dumps({"pairs": [entry]}))
    with pytest.raises(FileNotFoundError, match="pair 'p1' target file not found"):
        load_pair_set(tmp_path)
    flipped = np.diag([1.0, 1.0, -1.0, 1.0]).tolist()  # a mirror, not a rotation
    (tmp_path / "pairs.json").write_text(
        json.dumps({"pairs": [{**entry, "T_target_source": flipped}]})
    )
    with pytest.raises(ValueError, match="pair 'p1'.*not a proper rotation"):
        load_pair_set(tmp_path)


def test_unknown_layouts_say_what_was_looked_for(tmp_path):
    with pytest.raises(FileNotFoundError, match="pairs.json, gt.log .* sequences/ \\+ poses/"):
        load_pair_set(tmp_path)
    with pytest.raises(FileNotFoundError, match="pair set not found"):
        load_pair_set(tmp_path / "nope")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(ValueError, match="not a pair set file"):
        load_pair_set(tmp_path / "notes.txt")


def test_pair_is_immutable():
    pair = Pair("p", Path("a.ply"), Path("b.ply"), np.eye(4))
    with pytest.raises(dataclasses.FrozenInstanceError):
        pair.id = "q"
    with pytest.raises(ValueError, match="read-only"):
        pair.T_target_source[0, 3] = 1.0
    assert pair.overlap is None and pair.meta == {}


def test_pair_loads_any_supported_format(tmp_path):
    cloud = np.random.default_rng(2).normal(size=(20, 3))
    write_point_cloud(tmp_path / "a.pcd", cloud)
    write_point_cloud(tmp_path / "b.xyz", cloud)
    pair = Pair("p", tmp_path / "a.pcd", tmp_path / "b.xyz", np.eye(4))
    np.testing.assert_allclose(pair.load_source(), pair.load_target(), atol=1e-6)
    np.testing.assert_array_equal(pair.load_target(), read_point_cloud(tmp_path / "b.xyz"))

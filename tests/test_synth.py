"""The synthetic generator (export/data/synth): determinism, overlap bins, ground truth, splits.

Small settings (low resolution, few frames and fragments) keep the file fast;
one test renders a fragment with the default sensor to check its size.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from amr.export.data.synth import cli
from amr.export.data.synth.config import (
    FragmentConfig,
    PairConfig,
    SensorConfig,
    SynthConfig,
    TrajectoryConfig,
)
from amr.export.data.synth.generate import generate_pair_set, scene_fragments
from amr.export.data.synth.pairs import OverlapBins, relative_transform
from amr.export.data.synth.scene import build_scene
from amr.export.data.synth.seeds import SPLIT_CODES, scene_id, scene_key, scene_streams
from amr.geometry import make_transform, overlap_ratio
from amr.io.pairsets import load_pair_set

SMALL = SynthConfig(
    sensor=SensorConfig(width=80, height=60),
    trajectory=TrajectoryConfig(duration=30.0, walks=1),
    fragment=FragmentConfig(frames=6, per_scene=6, min_points=800, tsdf_voxel=0.02, tsdf_truncation=0.06),
    pairs=PairConfig(bins=4, max_per_scene_bin=2, max_scenes_factor=2.0),
)
LOW, HIGH, N_PAIRS = 0.1, 0.9, 6


@pytest.fixture(scope="module")
def small_sets(tmp_path_factory):
    """The same request generated twice, and once with another seed."""
    root = tmp_path_factory.mktemp("synth")
    runs = {}
    for name, seed in (("a", 7), ("b", 7), ("other", 8)):
        runs[name] = generate_pair_set(root / name, "train", N_PAIRS, seed, LOW, HIGH, config=SMALL)
    return root, runs


def _arrays(folder: Path) -> dict[str, np.ndarray]:
    return {str(p.relative_to(folder)): np.load(p) for p in sorted(folder.rglob("*.npy"))}


def test_same_seed_gives_identical_files(small_sets):
    root, runs = small_sets
    assert runs["a"].pairs == N_PAIRS
    assert (root / "a" / "pairs.json").read_bytes() == (root / "b" / "pairs.json").read_bytes()
    a, b = _arrays(root / "a"), _arrays(root / "b")
    assert a.keys() == b.keys() and len(a) >= 2
    for key in a:
        assert a[key].dtype == np.float32 and a[key].shape[1] == 3
        np.testing.assert_array_equal(a[key], b[key])
    other = json.loads((root / "other" / "pairs.json").read_text())
    assert other["pairs"][0]["T_target_source"] != json.loads((root / "a" / "pairs.json").read_text())["pairs"][0][
        "T_target_source"]


def test_worker_processes_give_the_same_files(small_sets, tmp_path):
    root, _ = small_sets
    generate_pair_set(tmp_path, "train", N_PAIRS, 7, LOW, HIGH, config=SMALL, workers=2)
    assert (tmp_path / "pairs.json").read_bytes() == (root / "a" / "pairs.json").read_bytes()
    assert (tmp_path / "fragments.json").read_bytes() == (root / "a" / "fragments.json").read_bytes()


def test_pairs_load_and_overlap_is_in_the_requested_bins(small_sets):
    root, runs = small_sets
    pair_set = load_pair_set(root / "a")
    assert len(pair_set) == N_PAIRS
    bins = OverlapBins(LOW, HIGH, N_PAIRS, SMALL.pairs.bins)
    counts = np.zeros(bins.bins, dtype=int)
    for pair in pair_set:
        src, tgt = pair.load_source(), pair.load_target()
        measured = overlap_ratio(src, tgt, pair.T_target_source, SMALL.pairs.overlap_radius)
        assert measured == pytest.approx(pair.overlap, abs=1e-5)
        assert LOW <= pair.overlap <= HIGH
        backward = overlap_ratio(tgt, src, np.linalg.inv(pair.T_target_source), SMALL.pairs.overlap_radius)
        assert backward == pytest.approx(pair.meta["overlap_target"], abs=1e-5)
        counts[bins.bin_of(pair.overlap)] += 1
        assert pair.meta["scene"].startswith("train-s7-")
    np.testing.assert_array_equal(counts, bins.quotas)  # uniform: every bin holds its quota
    assert runs["a"].bin_counts == bins.quotas.tolist()
    manifest = json.loads((root / "a" / "synth.json").read_text())
    assert manifest["pairs"] == N_PAIRS and manifest["split"] == "train"


def test_ground_truth_matches_the_scene_geometry():
    import open3d as o3d

    frags = scene_fragments("val", 3, 0, SMALL)
    streams = scene_streams("val", 3, 0, SMALL.fragment.per_scene)
    scene = build_scene(streams["layout"], SMALL.scene)  # the same scene, rebuilt from its seed
    raycaster = scene.mesh.raycasting_scene()
    assert len(frags.points) >= 2
    def distances(points, pose):
        world = points.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        return raycaster.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()

    c, s = np.cos(np.deg2rad(4.0)), np.sin(np.deg2rad(4.0))
    nudge = make_transform(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
                           [0.05, -0.03, 0.04])
    for points, pose in zip(frags.points, frags.poses, strict=True):
        near = distances(points, pose)  # sensor noise and a coarse TSDF in these small settings
        assert np.median(near) < 0.02 and np.percentile(near, 90) < 0.05
        assert np.mean(near < 0.02) > 0.6
        assert np.mean(distances(points, pose @ nudge) < 0.02) < 0.75 * np.mean(near < 0.02)
    # under the ground truth the overlapping points lie on the other fragment; under a perturbed one not
    src, tgt, _ = max(frags.candidates, key=lambda c: c[2])
    T = relative_transform(frags.poses[src], frags.poses[tgt])
    good = overlap_ratio(frags.points[src], frags.points[tgt], T, 0.0375)
    angle = np.deg2rad(5.0)
    wrong = make_transform(np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                                     [0, 0, 1]]), [0.1, 0.0, 0.0]) @ T
    assert good > 0.3
    assert overlap_ratio(frags.points[src], frags.points[tgt], wrong, 0.0375) < 0.5 * good


def test_default_fragments_have_3dmatch_like_size():
    config = SynthConfig(fragment=FragmentConfig(per_scene=4), trajectory=TrajectoryConfig(walks=1))
    frags = scene_fragments("test", 5, 2, config)
    assert frags.points, "no fragment passed the minimum size"
    for points in frags.points:
        assert 5_000 <= len(points) <= 60_000
        diagonal = np.linalg.norm(points.max(0) - points.min(0))
        assert 1.5 < diagonal < 5.3  # inside 3DMatch's 3 m cube
        assert points[:, 2].min() >= 0.5 - 1e-6 and points[:, 2].max() <= 3.5 + 1e-6


def test_splits_never_share_scenes():
    keys = {scene_key(split, seed, index) for split in SPLIT_CODES for seed in range(3) for index in range(20)}
    assert len(keys) == len(SPLIT_CODES) * 3 * 20
    assert scene_id("test", 3, 7) == "test-s3-0007"
    meshes = [build_scene(scene_streams(split, 0, 0, 1)["layout"], SMALL.scene).mesh for split in SPLIT_CODES]
    for i in range(len(meshes)):
        for j in range(i + 1, len(meshes)):
            a, b = meshes[i].vertices, meshes[j].vertices
            assert a.shape != b.shape or not np.allclose(a, b)
    with pytest.raises(ValueError):
        scene_key("training", 0, 0)


def test_overlap_bins_share_the_pairs_evenly():
    bins = OverlapBins(0.1, 0.3, 200, 8)
    assert bins.quotas.sum() == 200 and bins.quotas.max() - bins.quotas.min() <= 1
    assert bins.bin_of(0.1) == 0 and bins.bin_of(0.3) == 7 and bins.bin_of(0.31) is None
    assert OverlapBins(0.1, 0.9, 3, 8).bins == 3
    with pytest.raises(ValueError):
        OverlapBins(0.5, 0.4, 10)


def test_cli_refuses_bad_requests(tmp_path, capsys):
    assert cli.main(["--out", str(tmp_path), "--min-overlap", "0.5", "--max-overlap", "0.4"]) == 2
    assert cli.main(["benchmark", "synth-nothing", "--out", str(tmp_path)]) == 2
    assert cli.main(["benchmark", "synth-lomatch-xl", "--split", "val", "--out", str(tmp_path)]) == 2  # test only
    assert "has no val split" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["--out", str(tmp_path), "--max-overlap", "30"])  # a percentage, not a fraction
    assert not any(tmp_path.iterdir())


def test_generator_does_not_import_torch():
    code = ("import sys, export; before = 'torch' in sys.modules; "
            "import amr.export.data.synth.generate, amr.export.data.synth.cli; "
            "assert before or 'torch' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])

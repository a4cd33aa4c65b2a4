"""The pose graph that turns registered pairs into one map (service/batch/posegraph.py)."""

import numpy as np
import pytest

from amr.batch.posegraph import (
    Edge,
    candidate_edges,
    chained_poses,
    edge_information,
    optimise_pose_graph,
    scan_descriptor,
    trajectory_kitti,
    trajectory_tum,
)
from amr.geometry import apply, invert, make_transform, random_rotation, rotation_error_deg

pytest.importorskip("open3d")


def loop_of_scans(num_scans: int = 14, seed: int = 0):
    """A walk around a ring corridor: world_from_scan poses and each scan's points (its frame),
    cut from one random world of wall-like clutter, so consecutive scans and the loop's ends overlap."""
    rng = np.random.default_rng(seed)
    angles = 2 * np.pi * np.arange(num_scans) / num_scans
    world = np.concatenate([
        np.c_[r * np.cos(t), r * np.sin(t), z] for r in (3.0, 5.0)
        for t, z in [(rng.uniform(0, 2 * np.pi, 6000), rng.uniform(0, 2, 6000))]])
    world = np.concatenate([world, rng.uniform([-5, -5, 0], [5, 5, 2], (3000, 3))])
    poses, scans = [], []
    for angle in angles:
        rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
        pose = make_transform(rotation, [4 * np.cos(angle), 4 * np.sin(angle), 0])
        near = world[np.linalg.norm(world[:, :2] - pose[:2, 3], axis=1) < 3.0]
        poses.append(pose)
        scans.append(apply(invert(pose), near))
    return poses, scans


def ate(poses, truth):
    """RMSE of the scan positions, both in scan 0's frame."""
    reference = invert(truth[0])
    return float(np.sqrt(np.mean([np.sum((p[:3, 3] - (reference @ t)[:3, 3]) ** 2) for p, t in zip(poses, truth, strict=True)])))


def test_optimisation_closes_the_loop_and_prunes_a_wrong_edge():
    rng = np.random.default_rng(1)
    truth, scans = loop_of_scans()
    n = len(truth)

    def relative(i, j):  # T_j_i: scan i into scan j
        return invert(truth[j]) @ truth[i]

    def drifted(transform, degrees):
        return make_transform(random_rotation(rng, degrees) @ transform[:3, :3], transform[:3, 3] + rng.normal(0, 0.03, 3))

    edges = [Edge(i, i + 1, drifted(relative(i, i + 1), 3.0), 0.9, True, "consecutive") for i in range(n - 1)]
    edges += [Edge(j, j + 2, drifted(relative(j, j + 2), 1.0), 0.95, True, "window") for j in range(0, n - 2, 3)]
    edges.append(Edge(0, n - 1, relative(0, n - 1), 0.99, True, "loop"))
    wrong = len(edges)
    edges.append(Edge(2, 9, make_transform(random_rotation(rng, 120), [1.0, -2.0, 0.0]), 0.95, True, "loop"))
    untrusted = len(edges)
    edges.append(Edge(4, 11, np.eye(4), 0.1, False, "loop"))
    information = [edge_information(scans[e.source], scans[e.target], e.transform, 0.1, e.confidence) for e in edges]

    result = optimise_pose_graph(n, edges, information, max_correspondence_distance=0.1)
    chained = chained_poses(n, edges)
    assert all(p is not None for p in result.poses) and result.unconnected == []
    assert ate(result.poses, truth) < 0.5 * ate(chained, truth)
    assert wrong in result.pruned and not result.kept[wrong]
    assert not result.kept[untrusted] and untrusted not in result.pruned  # left out, never in the graph
    last = invert(truth[0]) @ truth[-1]
    assert rotation_error_deg(result.poses[-1][:3, :3], last[:3, :3]) < 3.0


def test_a_scan_without_a_trusted_edge_is_reported_not_placed():
    truth, scans = loop_of_scans(6)
    rel = [invert(truth[i + 1]) @ truth[i] for i in range(5)]
    edges = [Edge(i, i + 1, rel[i], 0.9, True, "consecutive") for i in range(3)]
    edges += [Edge(3, 4, np.eye(4), 0.2, False, "consecutive"), Edge(4, 5, rel[4], 0.9, True, "consecutive")]
    information = [np.eye(6) * 100 for _ in edges]
    result = optimise_pose_graph(6, edges, information, max_correspondence_distance=0.1)
    assert result.unconnected == [4, 5]  # 5 is registered to 4 only, and 4 to nothing trusted
    chained = chained_poses(6, edges)  # the chain, as --merged does, places them on the untrusted link
    assert chained[4] is not None and chained[5] is not None


def test_candidate_edges_window_loops_and_small_folders():
    assert candidate_edges(4) == [(0, 1, "consecutive"), (0, 2, "all"), (0, 3, "all"), (1, 2, "consecutive"),
                                  (1, 3, "all"), (2, 3, "consecutive")]
    descriptors = np.eye(20)[[i % 10 for i in range(20)]]  # scan i looks like scan i + 10
    edges = candidate_edges(20, window=2, descriptors=descriptors, loop_candidates=1, all_pairs_up_to=5)
    kinds = {(i, j): kind for i, j, kind in edges}
    assert kinds[(0, 1)] == "consecutive" and kinds[(0, 2)] == "window" and (0, 3) not in kinds
    assert kinds[(0, 10)] == "loop" and kinds[(7, 17)] == "loop"
    assert len(edges) == len(set((i, j) for i, j, _ in edges))  # each pair once


def test_descriptor_and_trajectory_formats():
    rng = np.random.default_rng(2)
    feats = rng.normal(size=(50, 8))
    d = scan_descriptor(feats)
    assert d.shape == (16,) and np.isclose(np.linalg.norm(d), 1.0)
    poses = [np.eye(4), make_transform(random_rotation(rng), [1.0, 2.0, 3.0]), None]
    kitti = trajectory_kitti(poses).splitlines()
    assert len(kitti) == 2 and np.allclose(np.array(kitti[1].split(), float).reshape(3, 4), poses[1][:3])
    tum = trajectory_tum(poses).splitlines()
    assert len(tum) == 2 and tum[1].split()[0] == "1.000000"
    assert np.allclose(np.array(tum[1].split()[1:4], float), [1, 2, 3])

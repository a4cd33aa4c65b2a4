"""The weight-free structure-embedding geometry in numpy (service/geometry/structure.py)."""

from __future__ import annotations

import numpy as np
import pytest

from amr.geometry import random_rotation
from amr.geometry.structure import (
    StructureConfig,
    sinusoids,
    structure_codes,
    structure_indices,
)

CONFIG = StructureConfig(sigma_d=0.2, sigma_a_deg=15.0, angle_k=3, sinusoid_dim=8)


def superpoints(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 points in a 3 m box (no k-NN ties)."""
    return (np.random.default_rng(seed).random((n, 3)) * 3.0).astype(np.float32)


def reference_indices(points: np.ndarray, sigma_d: float, sigma_a: float, k: int):
    """float64 reference: distances / sigma_d and k-NN triplet angles (deg) / sigma_a, nearest first."""
    points = points.astype(np.float64)
    offsets = points[None, :, :] - points[:, None, :]
    distances = np.linalg.norm(offsets, axis=-1)
    k = min(k, len(points) - 1)
    order = np.argsort(distances + np.eye(len(points)) * 1e9, axis=1)[:, :k]
    anchors = offsets[np.arange(len(points))[:, None], order]  # (N, k, 3)
    cross = np.cross(anchors[:, None, :, :], offsets[:, :, None, :])
    dot = np.sum(anchors[:, None, :, :] * offsets[:, :, None, :], axis=-1)
    angles = np.degrees(np.arctan2(np.linalg.norm(cross, axis=-1), dot))
    return distances / sigma_d, angles / sigma_a


def test_sinusoids_layout():
    x = np.array([[0.0, 1.5], [2.0, -1.0]])
    out = sinusoids(x, 8)
    assert out.shape == (2, 2, 8) and out.dtype == np.float32
    assert np.allclose(out[0, 0, 0::2], 0.0) and np.allclose(out[0, 0, 1::2], 1.0)
    frequencies = np.array([10000.0 ** (-i / 8) for i in range(0, 8, 2)])
    assert np.allclose(out[0, 1, 0::2], np.sin(1.5 * frequencies), atol=1e-6)
    assert np.allclose(out[0, 1, 1::2], np.cos(1.5 * frequencies), atol=1e-6)
    with pytest.raises(ValueError, match="even"):
        sinusoids(x, 7)


@pytest.mark.parametrize("n", [2, 3, 4, 30])
def test_structure_indices_match_float64_reference(n):
    points = superpoints(n, seed=n)
    distance_indices, angle_indices, weights = structure_indices(points, CONFIG)
    ref_distances, ref_angles = reference_indices(points, 0.2, 15.0, 3)
    assert np.abs(distance_indices - ref_distances).max() < 1e-4
    k = min(3, n - 1)
    # the slots hold the k nearest in no particular order: compare sorted per (i, j)
    assert np.abs(np.sort(angle_indices[:, :, :k], -1) - np.sort(ref_angles, -1)).max() < 1e-3
    assert np.allclose(weights[:, :k], 1.0 / k) and np.all(weights[:, k:] == 0)
    assert np.all(np.diagonal(angle_indices, axis1=0, axis2=1) == 0)  # j = i: the zero vector


def test_angles_are_accurate_for_collinear_and_antiparallel_triplets():
    # points on a line: every angle is exactly 0 or 180 deg, where acos would lose ~0.02 deg
    points = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3.5, 0, 0], [5, 0, 0]], dtype=np.float32) * 0.7
    _, angle_indices, _ = structure_indices(points, CONFIG)
    degrees = angle_indices * 15.0
    off_diagonal = ~np.eye(5, dtype=bool)
    assert np.all(np.minimum(np.abs(degrees), np.abs(degrees - 180.0))[off_diagonal] < 1e-4)


def test_small_clouds_repeat_the_nearest_neighbour_with_weight_zero():
    points = superpoints(3, seed=5)  # 2 other points, 3 slots
    _, angle_indices, weights = structure_indices(points, CONFIG)
    assert np.allclose(weights, [[0.5, 0.5, 0.0]] * 3)
    _, nearest_angles = reference_indices(points, 0.2, 15.0, 1)  # the nearest neighbour only
    assert np.allclose(angle_indices[:, :, 2], nearest_angles[:, :, 0], atol=1e-3)
    single = structure_codes(points[:1], CONFIG)
    assert single.shape == (1, 1, 17)
    assert np.all(single[0, 0, 8:] == 0)  # no neighbour: no angular part, no flag


def test_codes_by_rows_and_chunks_equal_the_whole():
    points = superpoints(40, seed=2)
    whole = structure_codes(points, CONFIG)
    assert whole.shape == (40, 40, CONFIG.code_dim)
    assert np.array_equal(structure_codes(points, CONFIG, chunk_rows=7), whole)
    rows = np.array([0, 17, 39, 3])
    assert np.array_equal(structure_codes(points, CONFIG, rows=rows), whole[rows])
    distance_indices, angle_indices, weights = structure_indices(points, CONFIG)
    expected_mean = (sinusoids(angle_indices, 8) * weights[:, None, :, None]).sum(2)
    assert np.allclose(whole[..., :8], sinusoids(distance_indices, 8), atol=1e-6)
    assert np.allclose(whole[..., 8:16], expected_mean, atol=1e-6)
    assert np.all(whole[..., 16] == 1.0)
    with pytest.raises(ValueError, match="row indices"):
        structure_codes(points, CONFIG, rows=np.array([40]))


def test_codes_are_invariant_to_a_rigid_motion():
    points = superpoints(60, seed=3).astype(np.float64)
    moved = points @ random_rotation(np.random.default_rng(1)).T + np.array([3.0, -2.0, 5.0])
    original = structure_codes(points.astype(np.float32), CONFIG)
    assert np.abs(structure_codes(moved.astype(np.float32), CONFIG) - original).max() < 1e-4


def test_config_is_validated():
    with pytest.raises(ValueError, match="even"):
        StructureConfig(sinusoid_dim=7)
    with pytest.raises(ValueError, match="angle_k"):
        StructureConfig(angle_k=0)
    with pytest.raises(ValueError, match="positive"):
        StructureConfig(sigma_d=0.0)


def random_basis(config: StructureConfig, rank: int, seed: int = 0) -> np.ndarray:
    """(code_dim, rank) float32 orthonormal columns."""
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(config.code_dim, rank)))
    return q.astype(np.float32)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 45])
def test_projected_codes_equal_the_codes_times_the_basis(n):
    # the tables interpolate the projected sinusoids; the angles go through the pseudo-angle
    basis = random_basis(CONFIG, 6)
    projected_config = StructureConfig(0.2, 15.0, 3, 8, code_basis=basis.tolist())
    assert projected_config.head_code_dim == 6 and projected_config.without_basis() == CONFIG
    points = superpoints(n, seed=10 + n) * 4.0  # a 12 m box: distances up to 100 sigma_d
    expected = structure_codes(points, CONFIG).astype(np.float64) @ basis.astype(np.float64)
    projected = structure_codes(points, projected_config, chunk_rows=16)
    assert projected.shape == (n, n, 6) and projected.dtype == np.float32
    assert np.abs(projected - expected).max() < 2e-5  # float32 scalars of up to ~100: ulps of 1e-5
    rows = np.array([n - 1, 0])
    assert np.array_equal(structure_codes(points, projected_config, rows=rows, chunk_rows=16), projected[rows])


def test_projected_codes_keep_collinear_angles_and_the_diagonal():
    # 0 and 180 deg, and j = i (a zero vector), read as the exact codes do
    basis = random_basis(CONFIG, 5, seed=1)
    config = StructureConfig(0.2, 15.0, 3, 8, code_basis=basis)
    points = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3.5, 0, 0], [5, 0, 0]], dtype=np.float32) * 0.7
    expected = structure_codes(points, CONFIG).astype(np.float64) @ basis
    assert np.abs(structure_codes(points, config) - expected).max() < 1e-5


def test_a_code_basis_must_fit_the_codes():
    with pytest.raises(ValueError, match="code_basis"):
        StructureConfig(0.2, 15.0, 3, 8, code_basis=np.ones((16, 4)))
    with pytest.raises(ValueError, match="code_basis"):
        StructureConfig(0.2, 15.0, 3, 8, code_basis=np.ones((17, 18)))
    config = StructureConfig(0.2, 15.0, 3, 8, code_basis=np.ones((17, 4)))
    assert hash(config) == hash(StructureConfig(0.2, 15.0, 3, 8, code_basis=[[1.0] * 4] * 17))


def test_a_stray_far_point_gets_the_exact_codes_projected_not_a_huge_table(monkeypatch):
    # 1 km away, at sigma_d = 0.2 and 256 samples a unit, a table would need 1.3 M rows
    from amr.geometry import structure

    def no_table(*args):
        raise AssertionError("a table was built for a cloud too wide for one")

    monkeypatch.setattr(structure, "_projected_table", no_table)
    basis = random_basis(CONFIG, 6, seed=2)
    config = StructureConfig(0.2, 15.0, 3, 8, code_basis=basis)
    points = np.concatenate([superpoints(20, seed=4), [[1000.0, 0.0, 0.0]]]).astype(np.float32)
    expected = structure_codes(points, CONFIG).astype(np.float64) @ basis
    projected = structure_codes(points, config, chunk_rows=8)
    assert projected.shape == (21, 21, 6)
    assert np.abs(projected - expected).max() < 1e-4

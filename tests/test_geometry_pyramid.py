import numpy as np
import pytest

from amr.geometry import (
    PyramidConfig,
    build_pyramid,
    calibrate_limit,
    calibrate_neighbor_limits,
    grid_subsample,
    point_to_node_partition,
    radius_neighbors,
)


def test_grid_subsample_barycentres_and_order(rng):
    points = rng.uniform(0, 1, (5000, 3))
    sub, inverse = grid_subsample(points, 0.1, return_inverse=True)
    # one point per occupied voxel, each the mean of its members
    for row in rng.choice(len(sub), 10, replace=False):
        assert np.allclose(sub[row], points[inverse == row].mean(axis=0))
    keys = np.floor(sub / 0.1)
    assert len(np.unique(keys, axis=0)) == len(sub)
    # independent of the input order, bit for bit
    shuffled = grid_subsample(points[rng.permutation(len(points))], 0.1)
    assert np.allclose(shuffled, sub, atol=1e-12)
    assert grid_subsample(points.astype(np.float32), 0.1).dtype == np.float32


def test_grid_subsample_rejects_bad_input():
    with pytest.raises(ValueError):
        grid_subsample(np.zeros((0, 3)), 0.1)
    with pytest.raises(ValueError):
        grid_subsample(np.zeros((10, 3)), 0.0)


def test_grid_subsample_on_a_huge_extent(rng):
    # 1 km at 1 mm gives a key space past int64: the exact fallback must kick in
    points = np.r_[rng.uniform(0, 1e-2, (100, 3)), [[1e6, 1e6, 1e6]]]
    sub = grid_subsample(points, 1e-3)
    assert len(sub) <= 101 and np.isclose(sub[:, 0].max(), 1e6)


def brute_force_neighbors(queries, supports, radius):
    d = np.linalg.norm(queries[:, None] - supports[None], axis=-1)
    return [np.argsort(row)[: np.sum(row <= radius)] for row in d]


def test_radius_neighbors_sorted_padded_and_cut(rng):
    supports = rng.uniform(0, 1, (400, 3))
    queries = rng.uniform(0, 1, (50, 3))
    limit = 8
    result = radius_neighbors(queries, supports, 0.15, limit)
    assert result.shape == (50, limit) and result.dtype == np.int64
    for row, expected in zip(result, brute_force_neighbors(queries, supports, 0.15), strict=True):
        kept = expected[:limit]
        assert np.array_equal(row[: len(kept)], kept)
        assert np.all(row[len(kept) :] == len(supports))  # shadow padding


def test_calibrate_limit_keeps_the_requested_share():
    counts = np.arange(1, 101)
    limit = calibrate_limit(counts, 0.8)
    assert np.mean(counts <= limit) >= 0.8 and np.mean(counts <= limit - 1) < 0.8


def test_pyramid_indices_point_where_they_should(scene):
    points = grid_subsample(scene, 0.05)
    limits = calibrate_neighbor_limits([points], 0.05, 3)
    config = PyramidConfig(voxel_size=0.05, num_stages=3, neighbor_limits=limits)
    pyramid = build_pyramid(points, config)
    lengths = pyramid.lengths()
    assert lengths[0] == len(points) and lengths[0] > lengths[1] > lengths[2] > 0
    for i in range(3):
        stage = pyramid.points[i]
        nbrs = pyramid.neighbors[i]
        assert nbrs.shape == (lengths[i], limits[i])
        # each point is its own nearest neighbour, and every real neighbour is within the radius
        assert np.array_equal(nbrs[:, 0], np.arange(lengths[i]))
        padded = np.r_[stage, np.full((1, 3), 1e6)]
        dist = np.linalg.norm(padded[nbrs] - stage[:, None], axis=-1)
        real = nbrs < lengths[i]
        assert np.all(dist[real] <= config.stage_radius(i) + 1e-6)
        sorted_dist = np.where(real, dist, 1e9)  # padding sorts last
        assert np.all(np.diff(sorted_dist, axis=1) >= -1e-9)
    for i in range(2):
        coarse, fine = pyramid.points[i + 1], pyramid.points[i]
        pool = pyramid.subsampling[i]
        up = pyramid.upsampling[i]
        assert pool.shape == (lengths[i + 1], limits[i]) and pool.max() <= lengths[i]
        assert up.shape == (lengths[i], limits[i + 1]) and up.max() <= lengths[i + 1]
        # pooling gathers fine points around each coarse point
        padded = np.r_[fine, np.full((1, 3), 1e6)]
        real = pool < lengths[i]
        assert np.all(real[:, 0])
        assert np.all(np.linalg.norm(padded[pool] - coarse[:, None], axis=-1)[real] <= config.stage_radius(i) + 1e-6)
        # upsampling column 0 is the nearest coarse point of every fine point
        nearest = np.argmin(np.linalg.norm(fine[:, None] - coarse[None], axis=-1), axis=1)
        covered = up[:, 0] < lengths[i + 1]
        assert covered.mean() > 0.99
        assert np.array_equal(up[covered, 0], nearest[covered])
        assert np.all(up[:, 1:] == lengths[i + 1])  # only the nearest is searched: the decoder reads no other


def test_pyramid_of_a_cloud_does_not_depend_on_anything_else(scene, rng):
    points = grid_subsample(scene, 0.05)
    config = PyramidConfig(0.05, 3, (20, 20, 20))
    a, b = build_pyramid(points, config), build_pyramid(points.copy(), config)
    for x, y in zip(a.neighbors + a.subsampling + a.upsampling, b.neighbors + b.subsampling + b.upsampling, strict=True):
        assert np.array_equal(x, y)
    with pytest.raises(ValueError):
        PyramidConfig(0.05, 3, (20, 20))


def test_point_to_node_partition(rng):
    points = rng.uniform(0, 1, (2000, 3))
    nodes = grid_subsample(points, 0.25)
    patches = point_to_node_partition(points, nodes, max_points=16)
    nearest = np.argmin(np.linalg.norm(points[:, None] - nodes[None], axis=-1), axis=1)
    assert np.array_equal(patches.point_to_node, nearest)
    assert patches.node_knn_indices.shape == (len(nodes), 16)
    counts = np.bincount(nearest, minlength=len(nodes))
    assert np.array_equal(patches.node_knn_masks.sum(axis=1), np.minimum(counts, 16))
    assert np.array_equal(patches.node_masks, counts > 0)
    for node in rng.choice(len(nodes), 5, replace=False):
        members = np.flatnonzero(nearest == node)
        order = members[np.argsort(np.linalg.norm(points[members] - nodes[node], axis=1))][:16]
        row = patches.node_knn_indices[node]
        assert np.array_equal(row[: len(order)], order)
        assert np.all(row[len(order) :] == len(points))


def test_pyramid_with_threaded_neighbour_searches_is_the_same(rng):
    points = grid_subsample(rng.uniform(0.0, 1.0, size=(3000, 3)).astype(np.float32), 0.03)
    config = PyramidConfig(0.03, 3, (20, 20, 20))
    serial, threaded = build_pyramid(points, config), build_pyramid(points, config, workers=2)
    for name in ("points", "neighbors", "subsampling", "upsampling"):
        for a, b in zip(getattr(serial, name), getattr(threaded, name), strict=True):
            assert np.array_equal(a, b)

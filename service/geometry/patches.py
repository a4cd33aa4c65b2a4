"""Point-to-node partition: each fine point joins the patch of its nearest superpoint."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class Patches:
    """Patches of one cloud, with N fine points and M superpoints (nodes).

    point_to_node: (N,) int64, the nearest node of each fine point.
    node_knn_indices: (M, K) int64 fine-point indices of each patch, nearest
        first, padded with the shadow index N.
    node_knn_masks: (M, K) bool, True where node_knn_indices is a real point.
    node_masks: (M,) bool, True for nodes whose patch holds at least one point.
    """

    point_to_node: np.ndarray
    node_knn_indices: np.ndarray
    node_knn_masks: np.ndarray
    node_masks: np.ndarray


def point_to_node_partition(points_f: np.ndarray, nodes: np.ndarray, max_points: int) -> Patches:
    """Partitions fine points (N, 3) among nodes (M, 3), keeping at most `max_points` per patch.

    A point belongs only to its nearest node; in each patch the `max_points`
    points nearest to the node are kept (the rest stay assigned in
    point_to_node but are left out of node_knn_indices).
    """
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    points_f = np.asarray(points_f, dtype=np.float64)
    nodes = np.asarray(nodes, dtype=np.float64)
    num_points, num_nodes = len(points_f), len(nodes)
    if num_nodes == 0:
        raise ValueError("cannot partition into zero nodes")
    distances, point_to_node = cKDTree(nodes).query(points_f, k=1)
    point_to_node = np.asarray(point_to_node, dtype=np.int64)
    # Group by node, nearest first; a point's rank in its group is its column.
    order = np.lexsort((distances, point_to_node))
    sorted_nodes = point_to_node[order]
    counts = np.bincount(point_to_node, minlength=num_nodes)
    group_starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ranks = np.arange(num_points) - group_starts[sorted_nodes]
    keep = ranks < max_points
    node_knn_indices = np.full((num_nodes, max_points), num_points, dtype=np.int64)
    node_knn_indices[sorted_nodes[keep], ranks[keep]] = order[keep]
    node_knn_masks = node_knn_indices < num_points
    return Patches(point_to_node, node_knn_indices, node_knn_masks, counts > 0)

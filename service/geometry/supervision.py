"""Ground-truth patch correspondences from a known transform: training labels and matching metrics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .patches import Patches
from .transforms import apply


@dataclass(frozen=True)
class NodeCorrespondences:
    """C superpoint pairs whose patches overlap under the ground truth.

    indices: (C, 2) int64 [src node, tgt node].
    overlaps: (C,) float, mean of the two patches' shares of points that have
        a match in the other patch (GeoTransformer's patch overlap).
    """

    indices: np.ndarray
    overlaps: np.ndarray

    def __len__(self) -> int:
        return len(self.overlaps)


def patch_point_mask(patches: Patches, num_points: int) -> np.ndarray:
    """(N,) bool: fine points that are kept in some patch (node_knn_indices), not cut by the patch size."""
    mask = np.zeros(num_points + 1, dtype=bool)
    mask[patches.node_knn_indices.reshape(-1)] = True
    return mask[:num_points]


def node_correspondences(
    src_points_f: np.ndarray,
    tgt_points_f: np.ndarray,
    src_patches: Patches,
    tgt_patches: Patches,
    transform: np.ndarray,
    radius: float,
) -> NodeCorrespondences:
    """Superpoint pairs with overlapping patches under transform (4, 4, source into target).

    A fine point matches when, moved by the transform, a fine point of the
    other cloud lies within `radius`; only points kept in patches count. The
    cost is linear in the number of matched point pairs (no dense patch x
    patch distance matrices).
    """
    num_src, num_tgt = len(src_points_f), len(tgt_points_f)
    src_in_patch = patch_point_mask(src_patches, num_src)
    tgt_in_patch = patch_point_mask(tgt_patches, num_tgt)
    src_moved = apply(transform, np.asarray(src_points_f, dtype=np.float64))
    tgt_tree = cKDTree(np.asarray(tgt_points_f, dtype=np.float64))
    matches = cKDTree(src_moved).sparse_distance_matrix(tgt_tree, radius, output_type="ndarray")
    src_idx, tgt_idx = matches["i"].astype(np.int64), matches["j"].astype(np.int64)
    keep = src_in_patch[src_idx] & tgt_in_patch[tgt_idx]
    src_idx, tgt_idx = src_idx[keep], tgt_idx[keep]
    empty = NodeCorrespondences(np.zeros((0, 2), dtype=np.int64), np.zeros(0))
    if len(src_idx) == 0:
        return empty
    num_tgt_nodes = len(tgt_patches.node_masks)
    node_pair = src_patches.point_to_node[src_idx] * num_tgt_nodes + tgt_patches.point_to_node[tgt_idx]
    # count distinct matched points per node pair on each side
    src_unique = np.unique(node_pair * (num_src + 1) + src_idx)
    tgt_unique = np.unique(node_pair * (num_tgt + 1) + tgt_idx)
    pair_ids, src_counts = np.unique(src_unique // (num_src + 1), return_counts=True)
    tgt_pair_ids, tgt_counts = np.unique(tgt_unique // (num_tgt + 1), return_counts=True)
    assert np.array_equal(pair_ids, tgt_pair_ids)  # every pair holds matches on both sides
    src_nodes, tgt_nodes = pair_ids // num_tgt_nodes, pair_ids % num_tgt_nodes
    src_sizes = src_patches.node_knn_masks.sum(axis=1)[src_nodes]
    tgt_sizes = tgt_patches.node_knn_masks.sum(axis=1)[tgt_nodes]
    overlaps = 0.5 * (src_counts / src_sizes + tgt_counts / tgt_sizes)
    return NodeCorrespondences(np.stack([src_nodes, tgt_nodes], axis=1).astype(np.int64), overlaps)

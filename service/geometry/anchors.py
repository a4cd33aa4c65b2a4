"""Anchors: superpoints that lie in the overlap implied by a transform estimate (AMR, PEAL)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .patches import Patches
from .transforms import apply, invert


def matched_point_mask(
    query_points: np.ndarray, reference_tree: cKDTree, transform: np.ndarray, radius: float
) -> np.ndarray:
    """(N,) bool: query points (N, 3), moved by transform (4, 4), with a reference point within radius."""
    moved = apply(transform, np.asarray(query_points, dtype=np.float64))
    distances, _ = reference_tree.query(moved, k=1, distance_upper_bound=radius * (1 + 1e-9))
    return np.isfinite(distances)


def patch_anchor_mask(patches: Patches, point_mask: np.ndarray) -> np.ndarray:
    """(M,) bool: nodes whose patch (node_knn_indices) holds a point with point_mask (N,) True."""
    padded = np.concatenate([np.asarray(point_mask, dtype=bool), [False]])  # shadow index -> False
    return padded[patches.node_knn_indices].any(axis=1)


def compute_anchors(
    src_points_f: np.ndarray,
    tgt_points_f: np.ndarray,
    src_patches: Patches,
    tgt_patches: Patches,
    transform: np.ndarray,
    radius: float,
    tgt_tree: cKDTree | None = None,
    src_tree: cKDTree | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Anchor masks of both clouds under an estimate `transform` (4, 4, source into target).

    A source fine point (N, 3) is matched when, moved by the transform, it has a
    target fine point (M, 3) within `radius`; a superpoint is an anchor when its
    patch holds a matched point. The target side uses the inverse transform.
    Trees over the fine points may be passed in to reuse them across steps.

    Returns (src_anchor_mask (M_src,), tgt_anchor_mask (M_tgt,)), bool, fixed size.
    """
    tgt_tree = tgt_tree if tgt_tree is not None else cKDTree(np.asarray(tgt_points_f, dtype=np.float64))
    src_tree = src_tree if src_tree is not None else cKDTree(np.asarray(src_points_f, dtype=np.float64))
    src_matched = matched_point_mask(src_points_f, tgt_tree, transform, radius)
    tgt_matched = matched_point_mask(tgt_points_f, src_tree, invert(transform), radius)
    return patch_anchor_mask(src_patches, src_matched), patch_anchor_mask(tgt_patches, tgt_matched)

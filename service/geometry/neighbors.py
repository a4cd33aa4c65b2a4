"""Radius neighbours with fixed-width, shadow-padded index matrices."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def radius_neighbors(
    queries: np.ndarray,
    supports: np.ndarray,
    radius: float,
    limit: int,
    support_tree: cKDTree | None = None,
    workers: int = 1,
) -> np.ndarray:
    """Indices of the support points within `radius` of each query, nearest first.

    Args:
        queries: (Q, 3) query points.
        supports: (S, 3) support points.
        radius: search radius, in the units of the points (inclusive).
        limit: the width of the result; farther neighbours past it are cut.
        support_tree: a cKDTree over `supports`, to reuse one already built.
        workers: threads for the query (each query's answer is the same with any number).

    Returns:
        (Q, limit) int64 indices into `supports`, sorted by distance; missing
        entries hold the shadow index S, so `supports` padded with one extra
        row can be gathered without masks.
    """
    if limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    queries = np.asarray(queries, dtype=np.float64)
    tree = support_tree if support_tree is not None else cKDTree(np.asarray(supports, dtype=np.float64))
    num_supports = tree.n
    if len(queries) == 0:
        return np.full((0, limit), num_supports, dtype=np.int64)
    # cKDTree marks misses with index n and distance inf, which is exactly the shadow index;
    # the tiny slack makes the bound inclusive as in the reference radius search.
    _, indices = tree.query(queries, k=limit, distance_upper_bound=radius * (1 + 1e-9) + 1e-12,
                            workers=workers)
    indices = np.asarray(indices, dtype=np.int64).reshape(len(queries), limit)
    return indices


def neighbor_counts(queries: np.ndarray, supports: np.ndarray, radius: float) -> np.ndarray:
    """Number of supports (S, 3) within `radius` of each query (Q, 3): (Q,) int64, uncut."""
    tree = cKDTree(np.asarray(supports, dtype=np.float64))
    counts = tree.query_ball_point(np.asarray(queries, dtype=np.float64), r=radius, return_length=True)
    return np.asarray(counts, dtype=np.int64)


def calibrate_limit(counts: np.ndarray, keep_ratio: float = 0.8) -> int:
    """Smallest neighbour limit that keeps all neighbours of `keep_ratio` of the points.

    counts: (N,) neighbour counts gathered over sample clouds. Returns an int >= 1.
    """
    counts = np.asarray(counts)
    if counts.size == 0:
        raise ValueError("no neighbour counts to calibrate from")
    if not 0.0 < keep_ratio <= 1.0:
        raise ValueError(f"keep_ratio must be in (0, 1], got {keep_ratio}")
    ordered = np.sort(counts.reshape(-1))
    needed = int(np.ceil(keep_ratio * len(ordered)))  # points whose neighbours must all fit
    return max(1, int(ordered[needed - 1]))

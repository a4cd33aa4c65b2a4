"""Weighted Kabsch / Procrustes: the rigid transform that best maps one point set onto another."""

from __future__ import annotations

import numpy as np

from .transforms import make_transform


def weighted_kabsch_batch(
    src_points: np.ndarray, tgt_points: np.ndarray, weights: np.ndarray | None = None, eps: float = 1e-9
) -> np.ndarray:
    """Least-squares rigid transforms for B batches of correspondences.

    Args:
        src_points: (B, N, 3) source points.
        tgt_points: (B, N, 3) corresponding target points.
        weights: (B, N) non-negative weights (zero for padding); uniform if None.
        eps: guards batches whose weights sum to zero (they return identity-ish
            results and should be filtered by the caller).

    Returns:
        (B, 4, 4) transforms minimising sum_i w_i |R p_i + t - q_i|^2, with a
        reflection guard so every rotation has det +1.
    """
    src = np.asarray(src_points, dtype=np.float64)
    tgt = np.asarray(tgt_points, dtype=np.float64)
    if src.shape != tgt.shape or src.ndim != 3 or src.shape[-1] != 3:
        raise ValueError(f"expected two (B, N, 3) arrays, got {src.shape} and {tgt.shape}")
    if weights is None:
        weights = np.ones(src.shape[:2])
    weights = np.asarray(weights, dtype=np.float64)
    weights = weights / (weights.sum(axis=1, keepdims=True) + eps)
    src_centre = np.einsum("bn,bnc->bc", weights, src)
    tgt_centre = np.einsum("bn,bnc->bc", weights, tgt)
    src_centred = src - src_centre[:, None]
    tgt_centred = tgt - tgt_centre[:, None]
    # a batched product, not einsum's three-operand loop (0.23-0.25x the time, float64 rounding
    # apart: bench/speed_study/normals_kabsch.py)
    covariance = np.matmul(np.swapaxes(weights[:, :, None] * src_centred, 1, 2), tgt_centred)
    u, _, vt = np.linalg.svd(covariance)
    v = np.swapaxes(vt, -1, -2)
    ut = np.swapaxes(u, -1, -2)
    reflection = np.sign(np.linalg.det(v @ ut))
    reflection = np.where(reflection == 0, 1.0, reflection)
    correction = np.tile(np.eye(3), (len(src), 1, 1))
    correction[:, 2, 2] = reflection
    rotation = v @ correction @ ut
    translation = tgt_centre - np.einsum("bij,bj->bi", rotation, src_centre)
    return make_transform(rotation, translation)


def weighted_kabsch(
    src_points: np.ndarray, tgt_points: np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray:
    """Rigid transform (4, 4) mapping src_points (N, 3) onto tgt_points (N, 3), weights (N,) optional."""
    src_points = np.asarray(src_points)
    if len(src_points) < 3:
        raise ValueError(f"Kabsch needs at least 3 correspondences, got {len(src_points)}")
    batch_weights = None if weights is None else np.asarray(weights)[None]
    return weighted_kabsch_batch(src_points[None], np.asarray(tgt_points)[None], batch_weights)[0]

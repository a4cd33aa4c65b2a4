"""Surface normals from the principal axes of each point's neighbourhood.

numpy's `eigh` on a stack of 3x3 matrices calls LAPACK once per matrix: 4.6-9.1 ms for the
3.3-6.1k neighbourhoods of a 3DMatch-size cloud here, against 1.6-2.6 ms for the closed form
(bench/speed_study/normals_kabsch.py). The smallest
eigenvector of a symmetric 3x3 matrix has a closed form (the trigonometric eigenvalues, then the
cross product of two rows of A - lambda I), which numpy evaluates for the whole stack in a few
dozen passes. Where the two smallest eigenvalues nearly coincide (a neighbourhood along a line,
or no spread at all) the axis is ill-defined and the closed form ill-conditioned, so those
matrices get `eigh`'s answer, as before.
"""

from __future__ import annotations

import math

import numpy as np

# Matrices whose two smallest eigenvalues lie closer than this share of their spread get eigh's
# eigenvector: the closed form's error grows as float64 eps / gap, so 1e-2 keeps it near 1e-14.
SMALLEST_GAP = 1e-2


def smallest_eigenvectors(matrices: np.ndarray) -> np.ndarray:
    """(N, 3) unit eigenvectors (sign arbitrary) of the smallest eigenvalue of N symmetric 3x3
    matrices (N, 3, 3), computed in float64 and returned in the matrices' float dtype."""
    matrices = np.asarray(matrices)
    if matrices.ndim != 3 or matrices.shape[1:] != (3, 3):
        raise ValueError(f"matrices must be (N, 3, 3), got {matrices.shape}")
    dtype = matrices.dtype if np.issubdtype(matrices.dtype, np.floating) else np.float64
    a = matrices.astype(np.float64)
    # scaled to entries of at most 1, so that the cubes below neither overflow nor underflow
    scale = np.abs(a).reshape(len(a), 9).max(axis=1)
    a = a / np.where(scale > 0, scale, 1.0)[:, None, None]
    a00, a11, a22, a01, a02, a12 = a[:, 0, 0], a[:, 1, 1], a[:, 2, 2], a[:, 0, 1], a[:, 0, 2], a[:, 1, 2]
    mean = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - mean, a11 - mean, a22 - mean
    spread = np.sqrt((b00 ** 2 + b11 ** 2 + b22 ** 2 + 2.0 * (a01 ** 2 + a02 ** 2 + a12 ** 2)) / 6.0)
    determinant = b00 * (b11 * b22 - a12 ** 2) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    safe = np.where(spread > 0, spread, 1.0)
    angle = np.arccos(np.clip(determinant / (2.0 * safe ** 3), -1.0, 1.0)) / 3.0
    largest = mean + 2.0 * spread * np.cos(angle)
    smallest = mean + 2.0 * spread * np.cos(angle + 2.0 * math.pi / 3.0)
    middle = 3.0 * mean - largest - smallest
    shifted = a - smallest[:, None, None] * np.eye(3)
    rows = shifted[:, 0], shifted[:, 1], shifted[:, 2]
    crosses = np.stack([np.cross(rows[0], rows[1]), np.cross(rows[0], rows[2]), np.cross(rows[1], rows[2])], axis=1)
    norms = np.einsum("nci,nci->nc", crosses, crosses)
    best = norms.argmax(axis=1)
    chosen = crosses[np.arange(len(a)), best]
    length = np.sqrt(norms[np.arange(len(a)), best])
    vectors = chosen / np.where(length > 0, length, 1.0)[:, None]
    ill = ~(middle - smallest > SMALLEST_GAP * (largest - smallest)) | ~(length > 0)
    if ill.any():
        vectors[ill] = np.linalg.eigh(matrices[ill])[1][:, :, 0]
    return vectors.astype(dtype)


def local_scatter(points: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """(N, 3, 3) scatter matrices (sums of outer products about their mean) of each point's
    neighbours; points: (P, 3); neighbours: (N, k) int indices into points."""
    gathered = points[neighbours]
    local = gathered - gathered.mean(axis=1, keepdims=True)
    return np.einsum("nki,nkj->nij", local, local)


def pca_normals(points: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """(N, 3) unoriented unit normals: the smallest principal axis of each point's neighbours.

    points: (P, 3); neighbours: (N, k) int indices into points (k >= 3 for a defined normal).
    """
    return smallest_eigenvectors(local_scatter(points, neighbours))


def pca_normals_and_variation(points: np.ndarray, neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """pca_normals, and (N,) each neighbourhood's surface variation: its smallest eigenvalue's
    share of the trace, 0 on a plane, 1/3 for spread alike in every direction (edges and corners
    lie between). The smallest eigenvalue is n^T S n of the normal, so no second decomposition."""
    scatter = local_scatter(points, neighbours)
    normals = smallest_eigenvectors(scatter)
    smallest = np.einsum("ni,nij,nj->n", normals, scatter, normals)
    trace = np.trace(scatter, axis1=1, axis2=2)
    variation = np.where(trace > 0, smallest / np.where(trace > 0, trace, 1.0), 0.0)
    return normals, np.clip(variation, 0.0, 1.0 / 3.0)

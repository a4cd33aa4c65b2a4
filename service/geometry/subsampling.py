"""Voxel-grid subsampling."""

from __future__ import annotations

import numpy as np

from amr.errors import RegistrationError

# Voxel coordinates must stay well inside int64 (the cast wraps silently above 2**63).
MAX_VOXEL_COORDINATE = 2.0**62


class GridRangeError(RegistrationError):
    """The points span more voxels than a 64-bit grid coordinate can count: finite coordinates,
    but far too large (or a voxel far too small) for any grid."""


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Integer voxel coordinates (N, 3) int64 of points (N, 3) on a grid anchored at floor(min / voxel)."""
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    points = np.asarray(points, dtype=np.float64)
    origin = np.floor(points.min(axis=0) / voxel_size) * voxel_size
    cells = np.floor((points - origin) / voxel_size)
    if not np.all(cells < MAX_VOXEL_COORDINATE):
        raise GridRangeError(f"these clouds cannot be registered: they span {float(np.max(cells)):.3g} voxels of "
                             f"{voxel_size:.3g}, beyond any grid; check their units (voxel_size or unit_scale)")
    return cells.astype(np.int64)


def grid_subsample(
    points: np.ndarray, voxel_size: float, return_inverse: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Barycentre of the points in each occupied voxel.

    Args:
        points: (N, 3) coordinates, N >= 1.
        voxel_size: voxel edge, in the units of the points.
        return_inverse: also return, per input point, the row of its voxel.

    Returns:
        (M, 3) barycentres in the input dtype (float32 stays float32), ordered by
        voxel key (x-major lexicographic), so the order is deterministic and
        independent of the input order; and optionally (N,) int64 voxel rows.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must be (N, 3) with N >= 1, got {points.shape}")
    keys = voxel_keys(points, voxel_size)
    extent = [int(e) for e in keys.max(axis=0) + 1]
    if extent[0] * extent[1] * extent[2] < 2**62:
        flat = np.ravel_multi_index(keys.T, extent)
        _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    else:  # a grid too fine for one int64 key: unique rows are slower but exact
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    points64 = points.astype(np.float64, copy=False)
    sums = np.stack(
        [np.bincount(inverse, weights=points64[:, axis], minlength=len(counts)) for axis in range(3)],
        axis=1,
    )
    barycentres = (sums / counts[:, None]).astype(points.dtype, copy=False)
    if return_inverse:
        return barycentres, inverse.astype(np.int64)
    return barycentres


def random_subset(count: int, at_most: int, seed: int = 0) -> np.ndarray | None:
    """Sorted indices of a seeded uniform choice of at_most of count rows, without replacement
    (for display: the same input shows the same points); None when count <= at_most (keep all)."""
    if count <= at_most:
        return None
    return np.sort(np.random.default_rng(seed).choice(count, size=at_most, replace=False))

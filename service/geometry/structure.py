"""The weight-free part of GeoTransformer's geometric structure embedding, in numpy.

For superpoints x_i, x_j of ONE cloud the network's embedding is

    r_ij = proj_d(sin(d_ij / sigma_d)) + reduce_k proj_a(sin(angle_ijk / sigma_a)),

where d_ij = ||x_j - x_i||, x_k runs over the `angle_k` nearest neighbours of x_i (itself
excluded), angle_ijk is the angle in degrees between x_k - x_i and x_j - x_i, and sin(.) is the
sinusoidal code of `sinusoids`. Everything but the projections depends on the geometry alone,
so it lives here and is computed once per cloud: by training and torch inference
(export/nn/embedding.py wraps it) and by the onnxruntime chain, which feeds the codes to every
head graph. With the mean over k the embedding is linear in `structure_codes`; the max
reduction (GeoTransformer's own) reads `structure_indices` and projects before reducing.

Invariant to a rigid motion of the cloud (distances and angles only). Neighbours: exactly
`angle_k` slots per point; when a point has fewer other points (N <= angle_k) the missing slots
repeat its nearest neighbour with weight 0, so the max and the weighted mean over the valid
ones are unchanged; with N == 1 there is no angular part.

Units: points and sigma_d in model units, angles in degrees. All arrays float32.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StructureConfig:
    """The structure embedding's weight-free settings (a bundle's manifest carries them).

    sigma_d: distance scale, model units; sigma_a_deg: angle scale, degrees;
    angle_k: nearest neighbours for the triplet angles; sinusoid_dim: width s of each
    sinusoidal code (even).
    """

    sigma_d: float = 0.2
    sigma_a_deg: float = 15.0
    angle_k: int = 3
    sinusoid_dim: int = 32

    def __post_init__(self) -> None:
        if self.sinusoid_dim <= 0 or self.sinusoid_dim % 2:
            raise ValueError(f"sinusoid_dim must be even and positive, got {self.sinusoid_dim}")
        if self.angle_k < 1:
            raise ValueError(f"angle_k must be >= 1, got {self.angle_k}")
        if not (self.sigma_d > 0 and self.sigma_a_deg > 0):
            raise ValueError(f"sigma_d and sigma_a_deg must be positive, got {self.sigma_d}, {self.sigma_a_deg}")

    @property
    def code_dim(self) -> int:
        """Width of a code: distance sinusoid, mean angular sinusoid, has-neighbour flag."""
        return 2 * self.sinusoid_dim + 1


@functools.lru_cache(maxsize=16)
def _sinusoid_table(dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Frequencies (w_0, w_0, w_1, w_1, ...) and phases (0, pi/2, 0, pi/2, ...), (dim,) float32."""
    frequencies = np.array([10000.0 ** (-2.0 * (i // 2) / dim) for i in range(dim)], dtype=np.float32)
    phases = np.array([0.5 * math.pi * (i % 2) for i in range(dim)], dtype=np.float32)
    frequencies.setflags(write=False)
    phases.setflags(write=False)
    return frequencies, phases


def _sinusoids_into(x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """sinusoids(x, out.shape[-1]) written into out (..., dim) without temporaries."""
    frequencies, phases = _sinusoid_table(out.shape[-1])
    np.multiply(x[..., None], frequencies, out=out)
    out += phases
    return np.sin(out, out=out)


def sinusoids(x: np.ndarray, dim: int) -> np.ndarray:
    """Transformer-style sinusoids of real values: x (...) -> (..., dim) float32,
    [sin(x w_0), cos(x w_0), sin(x w_1), cos(x w_1), ...] with w_i = 10000^(-2 i / dim).

    cos(y) is computed as sin(y + pi/2): one sin per entry (the angular part evaluates
    N^2 k dim of them); the phase shift costs about 1 ulp of x w."""
    if dim <= 0 or dim % 2:
        raise ValueError(f"sinusoids need an even positive dim, got {dim}")
    x = np.asarray(x, dtype=np.float32)
    return _sinusoids_into(x, np.empty((*x.shape, dim), dtype=np.float32))


def _row_indices(num_points: int, rows: np.ndarray | None) -> np.ndarray:
    if rows is None:
        return np.arange(num_points)
    rows = np.asarray(rows, dtype=np.int64).reshape(-1)
    if len(rows) and (rows.min() < 0 or rows.max() >= num_points):
        raise ValueError(f"row indices must lie in [0, {num_points}), got {rows.min()}..{rows.max()}")
    return rows


def structure_indices(points: np.ndarray, config: StructureConfig, rows: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The scalar inputs of the embedding, for the rows i in `rows` (R,) int (default all, R = N;
    a row depends on all points but on no other row, so rows can be computed in chunks).

    points: (N, 3) superpoints, model units.
    Returns distance_indices (R, N) = d_ij / sigma_d; angle_indices (R, N, k) = angle_ijk in
    degrees / sigma_a (missing neighbours repeat the nearest one); neighbour_weights (R, k) =
    1 / (valid neighbours of i) for valid slots, 0 otherwise (all 0 when N == 1).
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    num_points, k = len(points), config.angle_k
    rows = _row_indices(num_points, rows)
    offsets = points[None, :, :] - points[rows][:, None, :]  # (R, N, 3): x_j - x_i, exact 0 at j = i
    sq_distances = np.einsum("rnc,rnc->rn", offsets, offsets)
    distance_indices = np.sqrt(sq_distances) / np.float32(config.sigma_d)

    num_valid = min(k, num_points - 1)
    if num_valid > 0:
        others = sq_distances.copy()
        others[np.arange(len(rows)), rows] = np.inf  # a point is not its own neighbour
        nearest = np.argpartition(others, num_valid - 1, axis=1)[:, :num_valid]  # (R, k_valid), unordered
        first = np.take_along_axis(others, nearest, 1).argmin(1)
        padding = np.take_along_axis(nearest, first[:, None], 1)  # the nearest one
        neighbours = np.concatenate([nearest, np.repeat(padding, k - num_valid, axis=1)], axis=1)
    else:
        neighbours = np.repeat(rows[:, None], k, axis=1)  # N == 1: itself, weight 0
    anchor_vectors = np.take_along_axis(offsets, neighbours[:, :, None], 1)  # (R, k, 3)

    # angle between x_k - x_i and x_j - x_i as atan2(|a x b|, a . b): accurate near 0 and 180 deg,
    # where acos of the cosine loses about 0.02 deg; a zero vector (j = i) gives 0
    angle_indices = np.empty((len(rows), num_points, k), dtype=np.float32)
    ox, oy, oz = offsets[..., 0], offsets[..., 1], offsets[..., 2]
    to_index = np.float32(180.0 / math.pi / config.sigma_a_deg)
    for slot in range(k):
        ax, ay, az = (anchor_vectors[:, slot, c, None] for c in range(3))  # (R, 1) each
        sine = np.sqrt((ay * oz - az * oy) ** 2 + (az * ox - ax * oz) ** 2 + (ax * oy - ay * ox) ** 2)
        cosine = ax * ox + ay * oy + az * oz + np.float32(0.0)  # -0.0 + 0.0 = +0.0: atan2(0, -0) is pi
        angle_indices[:, :, slot] = np.arctan2(sine, cosine) * to_index

    weights = np.zeros((len(rows), k), dtype=np.float32)
    if num_valid > 0:
        weights[:, :num_valid] = np.float32(1.0 / num_valid)
    return distance_indices, angle_indices, weights


def structure_codes(points: np.ndarray, config: StructureConfig, rows: np.ndarray | None = None,
                    chunk_rows: int = 64) -> np.ndarray:
    """Codes c_ij of the rows `rows` (R,) int (default all): (R, N, 2 s + 1) float32,
    [sin(d_ij / sigma_d), weighted mean over k of sin(angle_ijk / sigma_a), has_neighbour_i],
    so that with the mean reduction the embedding is c_ij @ W.T + b.

    points: (N, 3) superpoints, model units. Rows are computed `chunk_rows` at a time into one
    preallocated output, so the temporaries stay at a few (chunk_rows, N, s) arrays however
    large N is (the output itself is 4 N^2 (2 s + 1) bytes: 37 MB at N = 375, s = 32).
    """
    points = np.asarray(points, dtype=np.float32)
    rows = _row_indices(len(points), rows)
    s = config.sinusoid_dim
    codes = np.empty((len(rows), len(points), config.code_dim), dtype=np.float32)
    if len(rows) == 0:
        return codes
    chunk_rows = max(int(chunk_rows), 1)
    # contiguous scratch, copied into the interleaved output once: writing the sinusoids
    # straight into its strided (.., s) slices took twice as long
    scratch = np.empty((min(chunk_rows, len(rows)), len(points), s), dtype=np.float32)
    mean = np.empty_like(scratch)
    for start in range(0, len(rows), chunk_rows):
        chunk = slice(start, start + chunk_rows)
        distance_indices, angle_indices, weights = structure_indices(points, config, rows[chunk])
        num_rows = len(distance_indices)
        out, sines, acc = codes[chunk], scratch[:num_rows], mean[:num_rows]
        out[..., :s] = _sinusoids_into(distance_indices, sines)
        acc.fill(0.0)
        # every row has the same min(k, N - 1) valid slots of weight 1 / that: sum, then scale once
        valid_slots = np.flatnonzero(weights[0] > 0)
        for slot in valid_slots:
            acc += _sinusoids_into(angle_indices[:, :, slot], sines)
        if len(valid_slots):
            acc *= weights[0, valid_slots[0]]
        out[..., s : 2 * s] = acc
        out[..., 2 * s] = weights.sum(1)[:, None]
    return codes

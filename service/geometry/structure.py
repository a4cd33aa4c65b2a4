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

A bundle may also carry a `code_basis` B (2 s + 1, r): its heads then read the projected codes
c_ij @ B instead (r of them, about a third of 2 s + 1), and c_ij @ B is evaluated without the
sinusoids, from tables of the projected sinusoid of one scalar with linear interpolation. The
codes of real clouds span few directions (most sinusoid frequencies are far below 1 over the
distances and angles a cloud holds, so those columns are nearly linear in each other), which is
why a small basis fitted on validation clouds reproduces the heads' scores to float32 rounding
(bench/project_structure_codes.py fits it and rewrites the heads).

Units: points and sigma_d in model units, angles in degrees. All arrays float32.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse


@dataclass(frozen=True)
class StructureConfig:
    """The structure embedding's weight-free settings (a bundle's manifest carries them).

    sigma_d: distance scale, model units; sigma_a_deg: angle scale, degrees;
    angle_k: nearest neighbours for the triplet angles; sinusoid_dim: width s of each
    sinusoidal code (even); code_basis: None, or the (2 s + 1, r) basis, row by row, that the
    codes are projected onto (see the module's docstring).
    """

    sigma_d: float = 0.2
    sigma_a_deg: float = 15.0
    angle_k: int = 3
    sinusoid_dim: int = 32
    code_basis: tuple[tuple[float, ...], ...] | None = None

    def __post_init__(self) -> None:
        if self.sinusoid_dim <= 0 or self.sinusoid_dim % 2:
            raise ValueError(f"sinusoid_dim must be even and positive, got {self.sinusoid_dim}")
        if self.angle_k < 1:
            raise ValueError(f"angle_k must be >= 1, got {self.angle_k}")
        if not (self.sigma_d > 0 and self.sigma_a_deg > 0):
            raise ValueError(f"sigma_d and sigma_a_deg must be positive, got {self.sigma_d}, {self.sigma_a_deg}")
        if self.code_basis is not None:
            basis = tuple(tuple(float(v) for v in row) for row in self.code_basis)
            widths = {len(row) for row in basis}
            if len(basis) != 2 * self.sinusoid_dim + 1 or len(widths) != 1 or not 0 < min(widths) <= len(basis):
                raise ValueError(f"code_basis must be ({2 * self.sinusoid_dim + 1}, r) with 0 < r <= "
                                 f"{2 * self.sinusoid_dim + 1}, got rows of widths {sorted(widths)} x {len(basis)}")
            object.__setattr__(self, "code_basis", basis)  # hashable, whatever sequence it came as

    @property
    def code_dim(self) -> int:
        """Width of a code: distance sinusoid, mean angular sinusoid, has-neighbour flag."""
        return 2 * self.sinusoid_dim + 1

    @property
    def head_code_dim(self) -> int:
        """Width of what the heads read: r with a code_basis, else code_dim."""
        return self.code_dim if self.code_basis is None else len(self.code_basis[0])

    def without_basis(self) -> StructureConfig:
        return StructureConfig(self.sigma_d, self.sigma_a_deg, self.angle_k, self.sinusoid_dim)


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


@dataclass(frozen=True)
class _Triplets:
    """The geometry of rows i of a cloud: offsets (R, N, 3) x_j - x_i (exact 0 at j = i),
    sq_distances (R, N), anchor_vectors (R, k, 3) x_k - x_i of the k nearest (missing ones repeat
    the nearest), weights (R, k) 1 / (valid neighbours) for valid slots, else 0."""

    offsets: np.ndarray
    sq_distances: np.ndarray
    anchor_vectors: np.ndarray
    weights: np.ndarray

    def sine_cosine(self, slot: int) -> tuple[np.ndarray, np.ndarray]:
        """(|a x b|, a . b), (R, N) each, for a = the slot's anchor vector and b = x_j - x_i; the
        cross product's norm, not sqrt(|a|^2 |b|^2 - (a . b)^2), which cancels near 0 and 180 deg
        (as acos of the cosine does: about 0.02 deg lost). a . b of a zero vector is +0.0."""
        ox, oy, oz = self.offsets[..., 0], self.offsets[..., 1], self.offsets[..., 2]
        ax, ay, az = (self.anchor_vectors[:, slot, c, None] for c in range(3))  # (R, 1) each
        sine = np.sqrt((ay * oz - az * oy) ** 2 + (az * ox - ax * oz) ** 2 + (ax * oy - ay * ox) ** 2)
        cosine = ax * ox + ay * oy + az * oz + np.float32(0.0)  # -0.0 + 0.0 = +0.0: atan2(0, -0) is pi
        return sine, cosine


def _triplets(points: np.ndarray, config: StructureConfig, rows: np.ndarray) -> _Triplets:
    num_points, k = len(points), config.angle_k
    offsets = points[None, :, :] - points[rows][:, None, :]
    sq_distances = np.einsum("rnc,rnc->rn", offsets, offsets)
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
    anchor_vectors = np.take_along_axis(offsets, neighbours[:, :, None], 1)
    weights = np.zeros((len(rows), k), dtype=np.float32)
    if num_valid > 0:
        weights[:, :num_valid] = np.float32(1.0 / num_valid)
    return _Triplets(offsets, sq_distances, anchor_vectors, weights)


def _checked_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    return points


def structure_indices(points: np.ndarray, config: StructureConfig, rows: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The scalar inputs of the embedding, for the rows i in `rows` (R,) int (default all, R = N;
    a row depends on all points but on no other row, so rows can be computed in chunks).

    points: (N, 3) superpoints, model units.
    Returns distance_indices (R, N) = d_ij / sigma_d; angle_indices (R, N, k) = angle_ijk in
    degrees / sigma_a (missing neighbours repeat the nearest one); neighbour_weights (R, k) =
    1 / (valid neighbours of i) for valid slots, 0 otherwise (all 0 when N == 1).
    """
    points = _checked_points(points)
    rows = _row_indices(len(points), rows)
    triplets = _triplets(points, config, rows)
    distance_indices = np.sqrt(triplets.sq_distances) / np.float32(config.sigma_d)
    # angle between x_k - x_i and x_j - x_i as atan2(|a x b|, a . b); a zero vector (j = i) gives 0
    angle_indices = np.empty((len(rows), len(points), config.angle_k), dtype=np.float32)
    to_index = np.float32(180.0 / math.pi / config.sigma_a_deg)
    for slot in range(config.angle_k):
        sine, cosine = triplets.sine_cosine(slot)
        angle_indices[:, :, slot] = np.arctan2(sine, cosine) * to_index
    return distance_indices, angle_indices, triplets.weights


# The projected codes read tables of g(t) = sinusoids(x(t)) @ B_block at even steps of a scalar t,
# interpolated linearly: off by at most step^2 / 8 |g''|. Distances, t = x = d / sigma_d, are
# sampled every 1/256 (2e-6 for the fastest sinusoid, frequency 1: about the float32 rounding of
# x itself, an ulp of 30 being 2e-6). Angles are read through the pseudo-angle
# t = p = cos / (sin + |cos|) in [-1, 1] (theta = atan2(1 - |p|, p), monotone, d theta / dp at
# most 2 rad), which costs a division where atan2 cost 21-25 ns a value, sampled every 1/4096
# (1e-6 at the fastest sinusoid).
_DISTANCE_STEP = 1.0 / 256.0
_PSEUDO_ANGLE_STEP = 1.0 / 4096.0
_PSEUDO_ANGLE_SAMPLES = int(round(2.0 / _PSEUDO_ANGLE_STEP)) + 2  # p = 1 itself has a right neighbour
# A cloud wider than 1024 sigma_d (205 model units at sigma_d = 0.2: one stray point far from a
# scan is enough) would need a table of millions of rows: such clouds get the exact codes times B
# instead (slower, memory bounded by the row chunks). Real scans need 4k-16k rows.
_MAX_DISTANCE_SAMPLES = 1 << 18
_TABLE_BLOCK = 1 << 15  # rows of the float64 sinusoids at a time while a table is built (8 MB)


@functools.lru_cache(maxsize=8)
def _projected_table(config: StructureConfig, distance_samples: int, num_valid: int) -> np.ndarray:
    """(distance_samples + _PSEUDO_ANGLE_SAMPLES, r) float32, computed in float64: g_d(i step) +
    the has-neighbour row of B (every row of a cloud of more than one point has it), then
    g_a(i step - 1) / num_valid (the mean over the valid slots)."""
    s = config.sinusoid_dim
    basis = np.asarray(config.code_basis, dtype=np.float64)
    frequencies, phases = (a.astype(np.float64) for a in _sinusoid_table(s))
    table = np.empty((distance_samples + _PSEUDO_ANGLE_SAMPLES, basis.shape[1]), dtype=np.float32)

    def fill(out: np.ndarray, scalars: np.ndarray, rows: np.ndarray, offset) -> None:
        for start in range(0, len(scalars), _TABLE_BLOCK):
            block = scalars[start : start + _TABLE_BLOCK]
            out[start : start + len(block)] = np.sin(block[:, None] * frequencies + phases) @ rows + offset

    fill(table[:distance_samples], np.arange(distance_samples) * _DISTANCE_STEP, basis[:s],
         basis[2 * s] if num_valid else 0.0)
    p = np.arange(_PSEUDO_ANGLE_SAMPLES) * _PSEUDO_ANGLE_STEP - 1.0
    fill(table[distance_samples:], np.degrees(np.arctan2(1.0 - np.abs(p), p)) / config.sigma_a_deg,
         basis[s : 2 * s] / max(num_valid, 1), 0.0)
    table.setflags(write=False)
    return table


def _exact_codes_projected(points: np.ndarray, config: StructureConfig, rows: np.ndarray, chunk_rows: int,
                           out: np.ndarray) -> np.ndarray:
    """out (R, N, r) = the exact codes of `rows` times B, `chunk_rows` rows at a time."""
    exact, basis = config.without_basis(), np.asarray(config.code_basis, dtype=np.float32)
    for start in range(0, len(rows), chunk_rows):
        chunk = rows[start : start + chunk_rows]
        np.matmul(structure_codes(points, exact, rows=chunk), basis, out=out[start : start + len(chunk)])
    return out


def _projected_codes(points: np.ndarray, config: StructureConfig, rows: np.ndarray, chunk_rows: int) -> np.ndarray:
    """c_ij @ B without the sinusoids (see `structure_codes`). Each code is a weighted sum of
    2 (1 + valid slots) table rows (two per interpolated scalar), i.e. one row of a sparse
    (R N, table rows) matrix times the table: scipy's sparse product runs that in one C loop,
    3x faster than the same gathers and sums as numpy passes (inner loops only r long)."""
    r, num_points = config.head_code_dim, len(points)
    codes = np.empty((len(rows), num_points, r), dtype=np.float32)
    if len(rows) == 0:
        return codes
    extent = float(np.linalg.norm(points.max(0) - points.min(0)))
    needed = int(math.ceil(extent / config.sigma_d / _DISTANCE_STEP * 1.001)) + 2
    if needed > _MAX_DISTANCE_SAMPLES:
        return _exact_codes_projected(points, config, rows, chunk_rows, codes)
    distance_samples = max(1024, 1 << (needed - 1).bit_length())  # clouds of similar extent share a table
    num_valid = min(config.angle_k, num_points - 1)
    table = _projected_table(config, distance_samples, num_valid)
    lookups = 1 + num_valid
    for start in range(0, len(rows), chunk_rows):
        chunk = rows[start : start + chunk_rows]
        triplets = _triplets(points, config, chunk)
        size = len(chunk) * num_points
        positions = np.empty((size, lookups), dtype=np.float32)  # in table rows
        np.sqrt(triplets.sq_distances.reshape(-1), out=positions[:, 0])
        positions[:, 0] *= np.float32(1.0 / (config.sigma_d * _DISTANCE_STEP))
        for slot in range(num_valid):
            sine, cosine = triplets.sine_cosine(slot)
            denominator = sine + np.abs(cosine)
            # j = i (a zero vector, 0 / 0) reads angle 0, p = 1, as atan2(0, 0) does
            pseudo = np.divide(cosine, denominator, out=np.ones_like(cosine), where=denominator > 0)
            positions[:, 1 + slot] = (pseudo.reshape(-1) + np.float32(1.0)) * np.float32(1.0 / _PSEUDO_ANGLE_STEP)
        index = positions.astype(np.int32)
        fraction = positions - index
        index[:, 1:] += distance_samples
        columns = np.empty((size, lookups, 2), dtype=np.int32)
        columns[..., 0], columns[..., 1] = index, index + 1
        weights = np.empty((size, lookups, 2), dtype=np.float32)
        weights[..., 1] = fraction
        np.subtract(np.float32(1.0), fraction, out=weights[..., 0])
        interpolation = sparse.csr_matrix(
            (weights.reshape(-1), columns.reshape(-1), np.arange(0, 2 * lookups * size + 1, 2 * lookups, dtype=np.int32)),
            shape=(size, len(table)))
        codes[start : start + len(chunk)] = (interpolation @ table).reshape(len(chunk), num_points, r)
    return codes


def structure_codes(points: np.ndarray, config: StructureConfig, rows: np.ndarray | None = None,
                    chunk_rows: int = 64) -> np.ndarray:
    """Codes c_ij of the rows `rows` (R,) int (default all): (R, N, 2 s + 1) float32,
    [sin(d_ij / sigma_d), weighted mean over k of sin(angle_ijk / sigma_a), has_neighbour_i],
    so that with the mean reduction the embedding is c_ij @ W.T + b. With a `code_basis` B
    (2 s + 1, r): c_ij @ B, (R, N, r), interpolated from tables (off by ~1e-6 relative).

    points: (N, 3) superpoints, model units. Rows are computed `chunk_rows` at a time into one
    preallocated output, so the temporaries stay at a few (chunk_rows, N, s) arrays however
    large N is (the output itself is 4 N^2 (2 s + 1) bytes: 37 MB at N = 375, s = 32).
    """
    points = _checked_points(points)
    rows = _row_indices(len(points), rows)
    chunk_rows = max(int(chunk_rows), 1)
    if config.code_basis is not None:
        return _projected_codes(points, config, rows, chunk_rows)
    s = config.sinusoid_dim
    codes = np.empty((len(rows), len(points), config.code_dim), dtype=np.float32)
    if len(rows) == 0:
        return codes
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

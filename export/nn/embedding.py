"""Geometric structure embedding of the superpoints of one cloud (GeoTransformer, section 3.2).

For superpoints x_i, x_j of ONE cloud the embedding r_ij (N, N, d) is

    r_ij = proj_d(sin(d_ij / sigma_d)) + reduce_k proj_a(sin(angle_ijk / sigma_a)),

where d_ij = ||x_j - x_i||, x_k runs over the `angle_k` nearest neighbours of x_i (itself
excluded), angle_ijk is the angle in degrees between x_k - x_i and x_j - x_i, sin(.) is the
sinusoidal embedding below and reduce is max or mean over k. It depends on pairwise
distances and angles only, so it is invariant to a rigid motion of the cloud.

Export notes (everything here traces to plain ONNX ops):
- Angles use `vector_angle`: an octant-reduced arctangent of (|a x b|, a . b), written with
  Atan/Div/Min/Max/Where. No atan2, no acos, no torch.cross (see `vector_angle`).
- Offsets x_j - x_i are materialised as an (N, N, 3) tensor; distances and angles come from
  them. This is tiny next to the (N, N, d) output, and unlike |x|^2 + |y|^2 - 2 x.y it is
  exact on the diagonal: the matmul form leaves sqrt(rounding) ~ 1e-3 m there, which would
  break the rigid invariance at the 1e-4 level. No cdist.
- The k-NN selection always picks exactly `angle_k` columns (a static size): the distance
  matrix is padded with `angle_k` sentinel columns, and a neighbour that is padding or the
  point itself (possible only when N <= angle_k) is marked invalid and replaced by the
  nearest neighbour, which leaves max and the weighted mean over the valid ones unchanged.
  This equals clamping k to min(angle_k, N - 1), but an exported graph stays correct for any
  N >= 1 instead of baking the trace-time k in. With N == 1 the angular part is 0.

Memory (fp32 bytes; N points, k = angle_k, d = hidden_dim, c = rows per chunk):
- output: 4 N^2 d;
- unchunked forward peak: about 4 (2 N^2 k d + 3 N^2 d): the angular sinusoid and its
  projection (N, N, k, d) side by side, plus the distance part and the output;
- chunked forward without grad: about 4 (N^2 d + 2 c N k d + 2 c N d), as the chunks are
  written into the preallocated output;
- with grad, unchunked: Linear saves its input, so the angular sinusoid (4 N^2 k d) plus the
  max indices (8 N^2 d) stay alive until backward; chunked, each chunk is checkpointed
  (only the (N, N, k) angles are kept, the chunk is recomputed in backward: ~1.7x time).
Measured peaks (single thread, "max", chunk 50): N = 400, d = 128: 719 MB unchunked,
207 MB chunked; N = 400, d = 256: 1.41 GB / 358 MB; N = 500, d = 256: 2.25 GB / 562 MB.
Chunking is skipped while tracing or exporting (a Python loop would bake N in).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

# Sentinel added to squared distances to push a column out of the k-NN (model units^2;
# scenes are far smaller than 1e5 units across).
_KNN_SENTINEL = 1e10


def is_exporting() -> bool:
    """True while torch.jit tracing, legacy ONNX export or torch.export (dynamo) is running."""
    return (
        torch.jit.is_tracing()
        or torch.onnx.is_in_onnx_export()
        or torch.compiler.is_exporting()
        or torch.compiler.is_compiling()
    )


def sinusoidal_embedding(x: Tensor, dim: int) -> Tensor:
    """Transformer-style sinusoids of a real-valued tensor.

    Args:
        x: (...) real values (already divided by their scale sigma).
        dim: even output width d.

    Returns:
        (..., d): [sin(x w_0), cos(x w_0), sin(x w_1), cos(x w_1), ...] with
        w_i = 10000^(-2 i / d). Computed as one sin(x w + phase), cos(y) = sin(y + pi/2),
        which halves the time against sin, cos and an interleaving copy (the angular part
        evaluates N^2 k d of them); the phase shift costs ~1 ulp of x w, about 1e-6 here.
    """
    if dim % 2 != 0:
        raise ValueError(f"sinusoidal embedding needs an even dim, got {dim}")
    frequencies, phases = _sinusoid_table(dim)
    frequencies = torch.tensor(frequencies, dtype=x.dtype, device=x.device)  # constants when traced
    phases = torch.tensor(phases, dtype=x.dtype, device=x.device)
    return torch.sin(x.unsqueeze(-1) * frequencies + phases)


@functools.lru_cache(maxsize=16)
def _sinusoid_table(dim: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Frequencies (w_0, w_0, w_1, w_1, ...) and phases (0, pi/2, 0, pi/2, ...) of width dim."""
    frequencies = tuple(10000.0 ** (-2.0 * (i // 2) / dim) for i in range(dim))
    phases = tuple(0.5 * math.pi * (i % 2) for i in range(dim))
    return frequencies, phases


def _safe_norm(vectors: Tensor) -> Tensor:
    """Euclidean norm over the last axis, (..., 3) -> (...), with a zero (not NaN) gradient at 0."""
    squared = (vectors * vectors).sum(-1)
    positive = squared > 0
    root = torch.sqrt(torch.where(positive, squared, torch.ones_like(squared)))
    return torch.where(positive, root, torch.zeros_like(squared))


def cross_product(a: Tensor, b: Tensor) -> Tensor:
    """a x b over the last axis, written out (torch.cross does not export): (..., 3) -> (..., 3)."""
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=-1)


def nonnegative_atan2(y: Tensor, x: Tensor) -> Tensor:
    """atan2(y, x) for y >= 0, in [0, pi], from ONNX-basic ops.

    The ratio fed to atan is min(|x|, y) / max(|x|, y) <= 1, then the octant and the sign of
    x are restored. Every branch is finite for every input (the divisor is max(|x|, y) or 1
    when both are 0), so neither the forward nor the gradient of torch.where's unused branch
    can produce inf/NaN; atan(0, 0) = 0 like torch.atan2.
    """
    abs_x = x.abs()
    larger = torch.maximum(abs_x, y)
    smaller = torch.minimum(abs_x, y)
    ratio = smaller / torch.where(larger > 0, larger, torch.ones_like(larger))
    angle = torch.atan(ratio)  # [0, pi/4]
    angle = torch.where(y > abs_x, (0.5 * math.pi) - angle, angle)  # [0, pi/2]
    return torch.where(x < 0, math.pi - angle, angle)  # [0, pi]


def vector_angle(a: Tensor, b: Tensor) -> Tensor:
    """Angle in radians, [0, pi], between vectors a and b: (..., 3), (..., 3) -> (...).

    Computed as atan2(|a x b|, a . b) through `nonnegative_atan2`. Why this formula:
    - acos(clamped cosine) loses about sqrt(eps) ~ 3e-4 rad (0.02 deg) near 0 and 180 deg,
      which is exactly where x_j = x_k puts many entries, and its derivative is infinite at
      cos = +-1;
    - Kahan's 2 atan(|a|b| - b|a|| / |a|b| + b|a||) is as accurate but divides by zero for
      antiparallel vectors and needs the same guards for zero vectors;
    - the octant-reduced atan is accurate to float32 rounding over the whole range, exports
      with Atan/Div/Min/Max/Where, and has a bounded derivative away from a = 0 or b = 0.
    A zero vector (x_j = x_i on the diagonal) gives angle 0, as torch.atan2(0, 0) would.
    """
    sine_part = _safe_norm(cross_product(a, b))  # |a| |b| sin
    cosine_part = (a * b).sum(-1)  # |a| |b| cos
    return nonnegative_atan2(sine_part, cosine_part)


def structure_indices(
    points: Tensor, sigma_d: float, sigma_a_deg: float, angle_k: int, row_indices: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """The scalar inputs of the structure embedding of one cloud (no learned parameters).

    Args:
        points: (N, 3) superpoints.
        sigma_d: distance scale (model units); sigma_a_deg: angle scale in degrees.
        angle_k: neighbours per point for the triplet angles.
        row_indices: optional (R,) long, the rows i to compute (default all N, R = N); a row
            depends on all points but on no other row, so rows can be computed in chunks.

    Returns:
        distance_indices: (R, N) d_ij / sigma_d.
        angle_indices: (R, N, k) angle(x_k - x_i, x_j - x_i) in degrees / sigma_a, k = angle_k;
            invalid neighbours (N <= angle_k) repeat the nearest valid one.
        neighbour_weights: (R, k) 1 / (number of valid neighbours of i) for valid neighbours,
            0 otherwise (all 0 when N == 1).
    """
    num_points = points.shape[0]
    point_ids = torch.arange(num_points, device=points.device)
    if row_indices is None:
        row_indices, row_points = point_ids, points
    else:
        row_points = points[row_indices]
    offsets = points.unsqueeze(0) - row_points.unsqueeze(1)  # (R, N, 3): offsets[i, j] = x_j - x_i
    sq_distances = (offsets * offsets).sum(-1)  # (R, N), exact 0 on the diagonal
    distance_indices = _safe_norm(offsets) / sigma_d

    is_self = row_indices.unsqueeze(1) == point_ids.unsqueeze(0)  # (R, N)
    knn_scores = sq_distances + is_self.to(points.dtype) * _KNN_SENTINEL
    padding = torch.full_like(knn_scores[:, :1], 2.0 * _KNN_SENTINEL).expand(-1, angle_k)
    knn_scores = torch.cat([knn_scores, padding], dim=1)  # (R, N + k)
    knn_sq_distances, knn_indices = torch.topk(knn_scores, angle_k, dim=1, largest=False)
    knn_valid = knn_sq_distances < 0.5 * _KNN_SENTINEL  # (R, k)
    # Invalid slots repeat the nearest neighbour (slot 0; itself when N == 1), a real column.
    nearest = knn_indices[:, :1].expand(-1, angle_k)
    knn_indices = torch.where(knn_valid, knn_indices, nearest)

    anchor_vectors = offsets.gather(1, knn_indices.unsqueeze(-1).expand(-1, -1, 3))  # (R, k, 3)
    angles = vector_angle(anchor_vectors.unsqueeze(1), offsets.unsqueeze(2))  # (R, N, k)
    angle_indices = angles * (180.0 / math.pi / sigma_a_deg)

    valid = knn_valid.to(points.dtype)
    neighbour_weights = valid / valid.sum(1, keepdim=True).clamp(min=1.0)
    return distance_indices, angle_indices, neighbour_weights


@dataclass
class LinearPositionEmbedding:
    """A structure embedding kept in factored form: r_ij = weight @ codes_ij + bias.

    codes: (N, M, c) weight-free codes (sinusoids of distances and of the mean over the k
    angles); weight: (d, c); bias: (d,). Attention folds `weight` into its queries, so the
    (N, M, d) embedding is never built, and the codes, which depend on the geometry alone,
    can be computed once per scan and shared by every model that reads them.
    """

    codes: Tensor
    weight: Tensor
    bias: Tensor

    def materialise(self) -> Tensor:
        """(N, M, d): the embedding itself (for tests and the unfolded path)."""
        return self.codes @ self.weight.T + self.bias


class GeometricStructureEmbedding(nn.Module):
    """Pairwise geometric structure embedding of the superpoints of one cloud.

    Args:
        hidden_dim: d, width of the embedding (the transformer's hidden width).
        sigma_d: distance scale in model units; sigma_a_deg: angle scale in degrees.
        angle_k: nearest neighbours for the triplet angles.
        reduction: "max" or "mean" over the k angles.
        chunk_size: rows of the angular part computed at a time (None: all at once); see the
            module docstring for the memory formula. Ignored while tracing/exporting.
        sinusoid_dim: frequencies of the sinusoidal codes before projection to hidden_dim
            (None: hidden_dim, as GeoTransformer). The codes encode one scalar each, so a
            few dozen frequencies carry the information; fewer cut the N^2 k sin() cost,
            the largest part of a CPU training step, by hidden_dim / sinusoid_dim.
    """

    def __init__(
        self,
        hidden_dim: int,
        sigma_d: float,
        sigma_a_deg: float,
        angle_k: int,
        reduction: str = "max",
        chunk_size: int | None = None,
        sinusoid_dim: int | None = None,
    ) -> None:
        super().__init__()
        if reduction not in ("max", "mean"):
            raise ValueError(f"reduction must be 'max' or 'mean', got {reduction!r}")
        if angle_k < 1:
            raise ValueError(f"angle_k must be >= 1, got {angle_k}")
        self.hidden_dim = hidden_dim
        self.sigma_d = float(sigma_d)
        self.sigma_a_deg = float(sigma_a_deg)
        self.angle_k = int(angle_k)
        self.reduction = reduction
        self.chunk_size = chunk_size
        self.sinusoid_dim = int(sinusoid_dim or hidden_dim)
        if self.sinusoid_dim % 2:
            raise ValueError(f"sinusoid_dim must be even, got {self.sinusoid_dim}")
        self.proj_d = nn.Linear(self.sinusoid_dim, hidden_dim)
        self.proj_a = nn.Linear(self.sinusoid_dim, hidden_dim)

    def indices(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(N, 3) -> distance_indices (N, N), angle_indices (N, N, k), neighbour_weights (N, k)."""
        return structure_indices(points, self.sigma_d, self.sigma_a_deg, self.angle_k)

    def _angular_rows(self, angle_indices: Tensor, neighbour_weights: Tensor) -> Tensor:
        """(R, N, k), (R, k) -> (R, N, d): the reduced angular embedding of R rows."""
        sinusoids = sinusoidal_embedding(angle_indices, self.sinusoid_dim)  # (R, N, k, d_s)
        if self.reduction == "mean":
            weights = neighbour_weights.unsqueeze(1).unsqueeze(-1)  # (R, 1, k, 1)
            mean_sinusoid = (sinusoids * weights).sum(2)
            has_neighbour = neighbour_weights.sum(1).view(-1, 1, 1)  # 1, or 0 when N == 1
            return self.proj_a(mean_sinusoid) * has_neighbour
        # Invalid slots repeat a valid neighbour, so the max over all k equals the max over valid.
        projected = self.proj_a(sinusoids)  # (R, N, k, d)
        if torch.is_grad_enabled() and projected.requires_grad:
            # max(dim) keeps int64 indices; its backward is ~3x cheaper than amax's on CPU.
            reduced = projected.max(dim=2)[0]
        else:
            # amax (ReduceMax when exported) is ~5x faster than max(dim) in a forward pass.
            reduced = projected.amax(dim=2)
        has_neighbour = (neighbour_weights.sum(1) > 0).to(reduced.dtype).view(-1, 1, 1)
        return reduced * has_neighbour

    def _rows(
        self, distance_indices: Tensor, angle_indices: Tensor, neighbour_weights: Tensor
    ) -> Tensor:
        """(R, N), (R, N, k), (R, k) -> (R, N, d): the full embedding of R rows."""
        distance_embedding = self.proj_d(sinusoidal_embedding(distance_indices, self.sinusoid_dim))
        return distance_embedding + self._angular_rows(angle_indices, neighbour_weights)

    def embed(
        self, distance_indices: Tensor, angle_indices: Tensor, neighbour_weights: Tensor
    ) -> Tensor:
        """Embedding from precomputed indices (see `indices`): -> (N, N, d).

        With `chunk_size` (and not exporting) the rows are computed chunk by chunk: without
        grad straight into the preallocated output (peak = output + one chunk's
        temporaries), with grad each chunk is checkpointed (recomputed in backward).
        """
        chunk = self.chunk_size
        num_rows = angle_indices.shape[0]
        if chunk is None or is_exporting() or chunk >= num_rows:
            return self._rows(distance_indices, angle_indices, neighbour_weights)
        starts = range(0, num_rows, chunk)
        inputs = (distance_indices, angle_indices, neighbour_weights)
        use_checkpoint = torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters())
        if use_checkpoint:
            parts = [
                checkpoint(
                    self._rows, *(x[start : start + chunk] for x in inputs), use_reentrant=False
                )
                for start in starts
            ]
            return torch.cat(parts, dim=0)
        output = distance_indices.new_empty((num_rows, distance_indices.shape[1], self.hidden_dim))
        for start in starts:
            output[start : start + chunk] = self._rows(*(x[start : start + chunk] for x in inputs))
        return output

    @property
    def linear(self) -> bool:
        """With the mean over the k angles the embedding is linear in weight-free codes."""
        return self.reduction == "mean"

    def codes(self, points: Tensor, row_indices: Tensor | None = None) -> Tensor:
        """(N, 3) superpoints -> (R, N, 2 s + 1) codes, s = sinusoid_dim ("mean" reduction only):
        [sin(d_ij), weighted mean over k of sin(angle_ijk), has_neighbour_i], for the rows
        row_indices (R,) long (default all, R = N; see `structure_indices`)."""
        if not self.linear:
            raise ValueError("only the mean reduction is linear in its codes")
        distance_indices, angle_indices, neighbour_weights = structure_indices(
            points, self.sigma_d, self.sigma_a_deg, self.angle_k, row_indices)
        distance_codes = sinusoidal_embedding(distance_indices, self.sinusoid_dim)  # (R, N, s)
        weights = neighbour_weights.unsqueeze(1).unsqueeze(-1)  # (R, 1, k, 1)
        angle_codes = (sinusoidal_embedding(angle_indices, self.sinusoid_dim) * weights).sum(2)  # (R, N, s)
        has_neighbour = neighbour_weights.sum(1).view(-1, 1, 1).expand(-1, distance_indices.shape[1], 1)
        return torch.cat([distance_codes, angle_codes, has_neighbour], dim=-1)

    def code_weights(self) -> tuple[Tensor, Tensor]:
        """(weight (d, 2 s + 1), bias (d,)) with embedding = codes @ weight.T + bias; the angular
        bias applies only where a point has neighbours, hence its column of the codes."""
        weight = torch.cat([self.proj_d.weight, self.proj_a.weight, self.proj_a.bias.unsqueeze(1)], dim=1)
        return weight, self.proj_d.bias

    def factored(self, points: Tensor, codes: Tensor | None = None) -> LinearPositionEmbedding:
        """The embedding of (N, 3) points in factored form; codes (N, N, c) may be passed in."""
        weight, bias = self.code_weights()
        return LinearPositionEmbedding(self.codes(points) if codes is None else codes, weight, bias)

    def forward(self, points: Tensor) -> Tensor:
        """(N, 3) superpoints of one cloud -> (N, N, d) structure embedding."""
        return self.embed(*self.indices(points))

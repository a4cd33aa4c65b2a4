"""Geometric structure embedding of the superpoints of one cloud (GeoTransformer, section 3.2):
the learned projections over the weight-free geometry of `amr.geometry.structure`.

    r_ij = proj_d(sin(d_ij / sigma_d)) + reduce_k proj_a(sin(angle_ijk / sigma_a))

The distances, triplet angles and their sinusoids depend on the points alone and carry no
gradient (superpoints are data), so they are computed in numpy, by the same function that the
onnxruntime chain uses: one implementation for training, torch inference and serving. With the
mean over k the embedding is linear in those codes (`LinearPositionEmbedding`): attention folds
the projection into its queries and the (N, N, d) embedding is never built; an exported head
takes the codes as an input. The max reduction (GeoTransformer's) projects before reducing, so
it builds the embedding, chunk by chunk if asked; it cannot be exported.

Memory of the built embedding (fp32 bytes; N points, k = angle_k, s = sinusoid_dim, d =
hidden_dim, c = rows per chunk):
- output: 4 N^2 d;
- unchunked forward: the angular sinusoids (4 N^2 k s) and their projection (4 N^2 k d)
  side by side, plus the distance part and the output;
- chunked without grad: the output plus one chunk's 4 c N k (s + d);
- with grad, chunked: each chunk is checkpointed (recomputed in backward, about 1.7x time).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from amr.geometry.structure import (
    StructureConfig,
    sinusoids,
    structure_codes,
    structure_indices,
)


def is_exporting() -> bool:
    """True while torch.jit tracing, legacy ONNX export or torch.export (dynamo) is running."""
    return (
        torch.jit.is_tracing()
        or torch.onnx.is_in_onnx_export()
        or torch.compiler.is_exporting()
        or torch.compiler.is_compiling()
    )


def _points_array(points: Tensor) -> np.ndarray:
    if is_exporting():
        raise RuntimeError("the structure embedding is computed in numpy and cannot be traced: "
                           "export a head that takes the codes as an input (export/onnx_export.py)")
    return points.detach().to("cpu", torch.float32).numpy()


@dataclass
class LinearPositionEmbedding:
    """A structure embedding kept in factored form: r_ij = weight @ codes_ij + bias.

    codes: (N, M, c) weight-free codes (`amr.geometry.structure.structure_codes`);
    weight: (d, c); bias: (d,). Attention folds `weight` into its queries, so the (N, M, d)
    embedding is never built, and the codes, which depend on the geometry alone, can be
    computed once per scan and shared by every model that reads them.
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
        chunk_size: rows of the built embedding computed at a time (None: all at once); see
            the module docstring for the memory formula.
        sinusoid_dim: frequencies of the sinusoidal codes before projection to hidden_dim
            (None: hidden_dim, as GeoTransformer). The codes encode one scalar each, so a
            few dozen frequencies carry the information; fewer cut the N^2 k sin() cost by
            hidden_dim / sinusoid_dim.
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
        self.hidden_dim = hidden_dim
        self.structure = StructureConfig(float(sigma_d), float(sigma_a_deg), int(angle_k),
                                         int(sinusoid_dim or hidden_dim))
        self.reduction = reduction
        self.chunk_size = chunk_size
        self.proj_d = nn.Linear(self.sinusoid_dim, hidden_dim)
        self.proj_a = nn.Linear(self.sinusoid_dim, hidden_dim)

    @property
    def sinusoid_dim(self) -> int:
        return self.structure.sinusoid_dim

    @property
    def linear(self) -> bool:
        """With the mean over the k angles the embedding is linear in weight-free codes."""
        return self.reduction == "mean"

    def _rows(self, points: np.ndarray, rows: np.ndarray) -> Tensor:
        """(N, 3) points, (R,) row indices -> (R, N, d): the built embedding of those rows."""
        distance_indices, angle_indices, weights = structure_indices(points, self.structure, rows)
        dtype = self.proj_d.weight.dtype
        distance_embedding = self.proj_d(torch.from_numpy(sinusoids(distance_indices, self.sinusoid_dim)).to(dtype))
        angle_sinusoids = torch.from_numpy(sinusoids(angle_indices, self.sinusoid_dim)).to(dtype)  # (R, N, k, s)
        weights = torch.from_numpy(weights).to(dtype)
        if self.reduction == "mean":
            mean_sinusoid = (angle_sinusoids * weights[:, None, :, None]).sum(2)
            has_neighbour = weights.sum(1).view(-1, 1, 1)  # 1, or 0 when N == 1
            return distance_embedding + self.proj_a(mean_sinusoid) * has_neighbour
        # Missing slots repeat a valid neighbour, so the max over all k equals the max over valid.
        projected = self.proj_a(angle_sinusoids)  # (R, N, k, d)
        if torch.is_grad_enabled() and projected.requires_grad:
            reduced = projected.max(dim=2)[0]  # keeps int64 indices; backward ~3x cheaper than amax's
        else:
            reduced = projected.amax(dim=2)
        has_neighbour = (weights.sum(1) > 0).to(dtype).view(-1, 1, 1)
        return distance_embedding + reduced * has_neighbour

    def forward(self, points: Tensor) -> Tensor:
        """(N, 3) superpoints of one cloud -> (N, N, d) structure embedding, built.

        With `chunk_size` the rows are computed chunk by chunk: without grad straight into the
        preallocated output, with grad each chunk checkpointed (recomputed in backward)."""
        points_np = _points_array(points)
        num_rows = len(points_np)
        chunk = self.chunk_size
        if chunk is None or chunk >= num_rows:
            return self._rows(points_np, np.arange(num_rows)).to(points.device)
        starts = range(0, num_rows, chunk)
        if torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters()):
            parts = [checkpoint(self._rows, points_np, np.arange(start, min(start + chunk, num_rows)),
                                use_reentrant=False) for start in starts]
            return torch.cat(parts, dim=0).to(points.device)
        output = self.proj_d.weight.new_empty((num_rows, num_rows, self.hidden_dim))
        for start in starts:
            output[start : start + chunk] = self._rows(points_np, np.arange(start, min(start + chunk, num_rows)))
        return output.to(points.device)

    def codes(self, points: Tensor, row_indices: Tensor | None = None) -> Tensor:
        """(N, 3) superpoints -> (R, N, 2 s + 1) weight-free codes of the rows row_indices (R,)
        long (default all), "mean" reduction only; see `amr.geometry.structure`."""
        if not self.linear:
            raise ValueError("only the mean reduction is linear in its codes")
        rows = None if row_indices is None else row_indices.detach().cpu().numpy()
        codes = structure_codes(_points_array(points), self.structure, rows)
        return torch.from_numpy(codes).to(device=points.device, dtype=self.proj_d.weight.dtype)

    def code_weights(self) -> tuple[Tensor, Tensor]:
        """(weight (d, 2 s + 1), bias (d,)) with embedding = codes @ weight.T + bias; the angular
        bias applies only where a point has neighbours, hence its column of the codes."""
        weight = torch.cat([self.proj_d.weight, self.proj_a.weight, self.proj_a.bias.unsqueeze(1)], dim=1)
        return weight, self.proj_d.bias

    def factored(self, points: Tensor, codes: Tensor | None = None) -> LinearPositionEmbedding:
        """The embedding of (N, 3) points in factored form; codes (N, N, c) may be passed in."""
        weight, bias = self.code_weights()
        return LinearPositionEmbedding(self.codes(points) if codes is None else codes, weight, bias)

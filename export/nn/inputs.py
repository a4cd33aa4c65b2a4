"""Torch view of one cloud's `amr.geometry.Pyramid`: the index arrays the backbone reads."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from amr.geometry import Pyramid


def _as_tensor(array: np.ndarray, dtype: np.dtype) -> Tensor:
    """Zero-copy tensor of `array` when it already has `dtype` and is C-contiguous (else one copy)."""
    array = np.ascontiguousarray(array, dtype=dtype)
    if not array.flags.writeable:  # torch.from_numpy warns on read-only memory
        array = array.copy()
    return torch.from_numpy(array)


@dataclass
class PyramidTensors:
    """One cloud's pyramid as tensors. With S_i points at stage i and L_i the neighbour limit:

    points[i]: (S_i, 3) float32 coordinates.
    neighbors[i]: (S_i, L_i) int64 indices into points[i]; shadow index S_i.
    subsampling[i]: (S_{i+1}, L_i) int64 indices into points[i] (pooling i -> i+1); shadow S_i.
    upsampling[i]: (S_i, L_{i+1}) int64 indices into points[i+1], nearest first; shadow S_{i+1}.
    """

    points: list[Tensor]
    neighbors: list[Tensor]
    subsampling: list[Tensor]
    upsampling: list[Tensor]

    @classmethod
    def from_pyramid(cls, pyramid: Pyramid) -> PyramidTensors:
        """Wraps the numpy arrays of `pyramid` without copying them (torch.from_numpy)."""
        return cls(
            points=[_as_tensor(p, np.float32) for p in pyramid.points],
            neighbors=[_as_tensor(n, np.int64) for n in pyramid.neighbors],
            subsampling=[_as_tensor(s, np.int64) for s in pyramid.subsampling],
            upsampling=[_as_tensor(u, np.int64) for u in pyramid.upsampling],
        )

    @property
    def num_stages(self) -> int:
        return len(self.points)

    def lengths(self) -> tuple[int, ...]:
        """(S_0, ..., S_{num_stages-1})."""
        return tuple(int(p.shape[0]) for p in self.points)

    def to(self, device: torch.device | str) -> PyramidTensors:
        """A copy with every tensor on `device` (tensors already there are shared)."""
        return PyramidTensors(
            points=[p.to(device) for p in self.points],
            neighbors=[n.to(device) for n in self.neighbors],
            subsampling=[s.to(device) for s in self.subsampling],
            upsampling=[u.to(device) for u in self.upsampling],
        )

    def flatten(self) -> tuple[Tensor, ...]:
        """points_0.., neighbors_0.., subsampling_0.., upsampling_0.. (the ONNX input order)."""
        return (*self.points, *self.neighbors, *self.subsampling, *self.upsampling)

    @staticmethod
    def flat_names(num_stages: int) -> list[str]:
        """Names of the `flatten` tensors: points_0.., neighbors_0.., subsampling_0.., upsampling_0.."""
        names = [f"points_{i}" for i in range(num_stages)]
        names += [f"neighbors_{i}" for i in range(num_stages)]
        names += [f"subsampling_{i}" for i in range(num_stages - 1)]
        names += [f"upsampling_{i}" for i in range(num_stages - 1)]
        return names

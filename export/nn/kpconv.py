"""Rigid kernel point convolution (KPConv, Thomas et al. 2019) over shadow-padded neighbour indices.

Export-friendly: gathers, elementwise arithmetic and matmuls only (no boolean
indexing, no cdist, no loops over points).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

# Coordinate of the shadow support point: farther than any kernel point plus sigma.
SHADOW_COORDINATE = 1e6
# Kernel points sit at this fraction of the kernel radius (the KPConv and GeoTransformer default).
KERNEL_EXTENT_RATIO = 0.66


def kernel_points(
    num_points: int, dimension: int = 3, seed: int = 0, steps: int = 300
) -> np.ndarray:
    """A rigid kernel disposition in the unit ball, deterministic for a seed.

    Point 0 is the centre; the other num_points - 1 points minimise a Coulomb
    repulsion (between each other and from the centre) plus a harmonic pull to
    the centre, by `steps` steps of normalised, clipped gradient descent over a
    few seeded starts, keeping the start of lowest energy. The result is scaled
    so the farthest point is at radius 1 (the others sit near it).

    Returns:
        (num_points, dimension) float64; row 0 is the origin.
    """
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    if num_points == 1:
        return np.zeros((1, dimension))
    rng = np.random.default_rng(seed)
    num_starts = 8
    free = num_points - 1
    # Starts: random points in the ball of radius 0.5 (rejection-free: random direction, radius).
    directions = rng.normal(size=(num_starts, free, dimension))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    radii = 0.5 * rng.random((num_starts, free, 1)) ** (1.0 / dimension)
    points = directions * radii  # (B, F, D)

    pull = 10.0  # harmonic coefficient; the equilibrium shape does not depend on it, only its scale
    step, decay, clip = 1e-2, 0.99, 0.05
    eye = np.eye(free, dtype=bool)[None]
    for _ in range(steps):
        gradients = _energy_gradients(points, pull, eye)
        norms = np.linalg.norm(gradients, axis=-1, keepdims=True)
        moves = np.minimum(step * norms, clip) * gradients / (norms + 1e-12)
        points = points - moves
        step *= decay
    energies = _energy(points, pull, eye)
    best = points[int(np.argmin(energies))]
    best = best / np.linalg.norm(best, axis=-1).max()
    return np.concatenate([np.zeros((1, dimension)), best], axis=0)


def _pairwise(points: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Differences (B, F, F, D) and distances (B, F, F) with the diagonal set to inf."""
    differences = points[:, :, None, :] - points[:, None, :, :]
    distances = np.linalg.norm(differences, axis=-1)
    return differences, np.where(eye, np.inf, distances)


def _energy_gradients(points: np.ndarray, pull: float, eye: np.ndarray) -> np.ndarray:
    """Gradient (B, F, D) of the kernel energy of the free points (B, F, D)."""
    differences, distances = _pairwise(points, eye)
    repulsion = -(differences / distances[..., None] ** 3).sum(axis=2)
    centre_distance = np.linalg.norm(points, axis=-1, keepdims=True)
    repulsion -= points / np.maximum(centre_distance, 1e-9) ** 3  # from the fixed centre point
    return repulsion + pull * points


def _energy(points: np.ndarray, pull: float, eye: np.ndarray) -> np.ndarray:
    """Energy (B,) of the free points (B, F, D), scale-normalised so starts compare fairly."""
    _, distances = _pairwise(points, eye)
    centre_distance = np.linalg.norm(points, axis=-1)
    coulomb = 0.5 * (1.0 / distances).sum(axis=(1, 2)) + (1.0 / centre_distance).sum(axis=1)
    scale = centre_distance.max(axis=1)
    return coulomb * scale  # Coulomb energy of the disposition rescaled to unit radius


class KPConv(nn.Module):
    """Rigid KPConv with linear influence max(0, 1 - |x - k| / sigma).

    Args:
        in_channels: C_in.
        out_channels: C_out.
        kernel_size: K, number of kernel points (point 0 at the centre).
        radius: kernel radius; kernel points lie within KERNEL_EXTENT_RATIO * radius.
        sigma: influence distance of a kernel point.
        bias: add a learnt bias to the output.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        bias: bool = False,
    ) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.radius = float(radius)
        self.sigma = float(sigma)
        self.weights = nn.Parameter(torch.empty(kernel_size, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        disposition = kernel_points(kernel_size) * (KERNEL_EXTENT_RATIO * self.radius)
        # A buffer, so the disposition travels with the checkpoint.
        self.register_buffer("kernel_points", torch.from_numpy(disposition).float())
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))
        if self.bias is not None:
            # torch's fan_in of a (K, C_in, C_out) tensor, as kaiming_uniform_ used above
            fan_in = self.in_channels * self.out_channels
            bound = 1.0 / math.sqrt(fan_in)
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(
        self, q_points: Tensor, s_points: Tensor, s_feats: Tensor, neighbor_indices: Tensor
    ) -> Tensor:
        """Convolves support features at the query points.

        Args:
            q_points: (N, 3) query points.
            s_points: (M, 3) support points.
            s_feats: (M, C_in) support features.
            neighbor_indices: (N, H) int64 indices into the supports; M marks no neighbour.

        Returns:
            (N, C_out) features, divided by the number of real neighbours (those
            whose feature row sums above 0, as GeoTransformer counts them; at least 1).
        """
        num_queries, num_neighbors = neighbor_indices.shape
        flat_indices = neighbor_indices.reshape(-1)
        shadow_point = torch.full_like(s_points[:1], SHADOW_COORDINATE)
        s_points = torch.cat([s_points, shadow_point], dim=0)  # (M+1, 3)
        s_feats = torch.cat([s_feats, torch.zeros_like(s_feats[:1])], dim=0)  # (M+1, C_in)

        neighbor_points = s_points.index_select(0, flat_indices).reshape(
            num_queries, num_neighbors, -1
        )
        offsets = neighbor_points - q_points.unsqueeze(1)  # (N, H, 3)
        differences = offsets.unsqueeze(2) - self.kernel_points  # (N, H, K, 3)
        distances = torch.linalg.vector_norm(differences, dim=-1)  # (N, H, K); ONNX ReduceL2
        influence = torch.clamp(1.0 - distances / self.sigma, min=0.0)  # (N, H, K)

        neighbor_feats = s_feats.index_select(0, flat_indices).reshape(
            num_queries, num_neighbors, -1
        )
        weighted_feats = torch.matmul(influence.transpose(1, 2), neighbor_feats)  # (N, K, C_in)
        weights = self.weights.reshape(self.kernel_size * self.in_channels, self.out_channels)
        out_feats = torch.matmul(weighted_feats.reshape(num_queries, -1), weights)  # (N, C_out)

        real = (neighbor_feats.sum(dim=-1) > 0.0).to(out_feats.dtype)  # (N, H)
        neighbor_count = torch.clamp(real.sum(dim=-1, keepdim=True), min=1.0)  # (N, 1)
        out_feats = out_feats / neighbor_count
        if self.bias is not None:
            out_feats = out_feats + self.bias
        return out_feats

    def extra_repr(self) -> str:
        return (
            f"in_channels={self.in_channels}, out_channels={self.out_channels}, "
            f"kernel_size={self.kernel_size}, radius={self.radius:g}, sigma={self.sigma:g}, "
            f"bias={self.bias is not None}"
        )

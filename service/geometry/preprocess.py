"""Per-cloud preprocessing shared by training and serving: voxelise, pyramid, patches.

The same function prepares a training scan and a user's upload, so train and
serve cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .patches import Patches, point_to_node_partition
from .pyramid import Pyramid, PyramidConfig, build_pyramid
from .subsampling import grid_subsample


@dataclass(frozen=True)
class PreprocessConfig:
    """How a cloud in model units (metres at the training scale) becomes network input.

    voxel_size: input grid (stage 0); stage i runs at voxel_size * 2**i.
    num_stages, neighbor_limits, init_radius_factor: the KPConv pyramid.
    fine_stage: stage of the fine points (patches, fine matching); superpoints
        are the last stage.
    patch_size: points kept per superpoint patch.
    max_points: cap on stage-0 points after voxelisation; larger clouds are
        randomly subsampled (seeded) down to it.
    """

    voxel_size: float
    num_stages: int
    neighbor_limits: tuple[int, ...]
    fine_stage: int
    patch_size: int
    max_points: int = 30000
    init_radius_factor: float = 2.5

    def pyramid_config(self) -> PyramidConfig:
        return PyramidConfig(self.voxel_size, self.num_stages, tuple(self.neighbor_limits),
                             self.init_radius_factor)


@dataclass(frozen=True)
class PreparedCloud:
    """One cloud ready for the backbone: its pyramid and its fine-point patches."""

    pyramid: Pyramid
    patches: Patches
    fine_stage: int

    @property
    def points_f(self) -> np.ndarray:
        """(N_f, 3) fine points."""
        return self.pyramid.points[self.fine_stage]

    @property
    def points_c(self) -> np.ndarray:
        """(N_c, 3) superpoints."""
        return self.pyramid.points[-1]


def voxelise(points: np.ndarray, config: PreprocessConfig, rng: np.random.Generator | None = None) -> np.ndarray:
    """Grid-subsamples points (N, 3) at the input voxel and caps them at max_points.

    Returns (M, 3) float32. The cap keeps a random subset (rng, or a fixed seed
    so serving is deterministic).
    """
    sampled = grid_subsample(np.asarray(points, dtype=np.float32), config.voxel_size)
    if len(sampled) > config.max_points:
        rng = rng if rng is not None else np.random.default_rng(0)
        keep = np.sort(rng.choice(len(sampled), config.max_points, replace=False))
        sampled = sampled[keep]
    return sampled


def prepare_cloud(
    points: np.ndarray, config: PreprocessConfig, rng: np.random.Generator | None = None, workers: int = 1
) -> PreparedCloud:
    """Voxelises points (N, 3, model units), builds the pyramid and the patches of the fine points;
    workers: threads for the neighbour searches (the result does not depend on it)."""
    pyramid = build_pyramid(voxelise(points, config, rng), config.pyramid_config(), workers)
    patches = point_to_node_partition(pyramid.points[config.fine_stage], pyramid.points[-1], config.patch_size)
    return PreparedCloud(pyramid, patches, config.fine_stage)

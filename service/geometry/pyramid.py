"""The KPConv multi-scale pyramid of one cloud: points, neighbours, pooling and upsampling.

Each cloud gets its own pyramid (nothing is stacked across the pair), so a
scan's pyramid and backbone features never depend on its partner.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .neighbors import calibrate_limit, neighbor_counts, radius_neighbors
from .subsampling import grid_subsample


@dataclass(frozen=True)
class PyramidConfig:
    """How a pyramid is built.

    voxel_size: grid of stage 0 (the input is expected already subsampled at it).
        Stage i is subsampled at voxel_size * 2**i.
    num_stages: number of stages, >= 1.
    init_radius_factor: stage-0 neighbour radius in voxels (GeoTransformer: 2.5);
        the radius doubles per stage.
    neighbor_limits: width of the neighbour matrices per stage (calibrated
        from data with `calibrate_neighbor_limits`).
    """

    voxel_size: float
    num_stages: int
    neighbor_limits: tuple[int, ...]
    init_radius_factor: float = 2.5

    def __post_init__(self) -> None:
        if self.voxel_size <= 0:
            raise ValueError(f"voxel_size must be positive, got {self.voxel_size}")
        if self.num_stages < 1:
            raise ValueError(f"num_stages must be >= 1, got {self.num_stages}")
        if len(self.neighbor_limits) != self.num_stages:
            raise ValueError(
                f"need one neighbour limit per stage: {self.num_stages} stages, "
                f"{len(self.neighbor_limits)} limits"
            )

    def stage_voxel(self, stage: int) -> float:
        return self.voxel_size * 2.0**stage

    def stage_radius(self, stage: int) -> float:
        return self.init_radius_factor * self.voxel_size * 2.0**stage


@dataclass(frozen=True)
class Pyramid:
    """One cloud's pyramid. With S_i points at stage i:

    points[i]: (S_i, 3) float32 coordinates.
    neighbors[i]: (S_i, limit_i) int64 indices into points[i], shadow S_i.
    subsampling[i]: (S_{i+1}, limit_i) int64 indices into points[i] (pooling
        stage i into stage i+1), shadow S_i; i < num_stages - 1.
    upsampling[i]: (S_i, limit_{i+1}) int64 indices into points[i+1] (stage
        i+1 up to stage i): column 0 the nearest within 2 r_i, the other columns the
        shadow S_{i+1}. The decoder reads only the nearest (nearest upsampling), so only
        it is searched (the full search was 0.4x of a cloud's neighbour searches); the
        width stays the bundle graphs' input shape.
    """

    points: tuple[np.ndarray, ...]
    neighbors: tuple[np.ndarray, ...]
    subsampling: tuple[np.ndarray, ...]
    upsampling: tuple[np.ndarray, ...]

    @property
    def num_stages(self) -> int:
        return len(self.points)

    def lengths(self) -> tuple[int, ...]:
        return tuple(len(p) for p in self.points)


def stage_points(points: np.ndarray, config: PyramidConfig) -> list[np.ndarray]:
    """Points of every stage: stage 0 is `points` (N, 3) as float32, stage i > 0 its grid subsampling."""
    stages = [np.ascontiguousarray(points, dtype=np.float32)]
    for stage in range(1, config.num_stages):
        stages.append(grid_subsample(stages[-1], config.stage_voxel(stage)))
    return stages


def build_pyramid(points: np.ndarray, config: PyramidConfig, workers: int = 1) -> Pyramid:
    """Builds the pyramid of one cloud (N, 3), already voxelised at config.voxel_size; workers:
    threads for the neighbour searches (the result does not depend on it)."""
    stages = stage_points(points, config)
    trees = [cKDTree(stage.astype(np.float64)) for stage in stages]
    limits = config.neighbor_limits
    neighbors, subsampling, upsampling = [], [], []
    for i, stage in enumerate(stages):
        radius = config.stage_radius(i)
        neighbors.append(radius_neighbors(stage, stage, radius, limits[i], support_tree=trees[i], workers=workers))
        if i + 1 < len(stages):
            subsampling.append(
                radius_neighbors(stages[i + 1], stage, radius, limits[i], support_tree=trees[i], workers=workers)
            )
            nearest = radius_neighbors(stage, stages[i + 1], 2.0 * radius, 1, support_tree=trees[i + 1],
                                       workers=workers)
            padded = np.full((len(stage), limits[i + 1]), len(stages[i + 1]), dtype=np.int64)
            padded[:, :1] = nearest
            upsampling.append(padded)
    return Pyramid(tuple(stages), tuple(neighbors), tuple(subsampling), tuple(upsampling))


def calibrate_neighbor_limits(
    clouds: Iterable[np.ndarray],
    voxel_size: float,
    num_stages: int,
    init_radius_factor: float = 2.5,
    keep_ratio: float = 0.8,
) -> tuple[int, ...]:
    """Neighbour limits per stage that keep every neighbour for `keep_ratio` of the points.

    clouds: sample clouds (N_j, 3), each voxelised at voxel_size. Counting runs
    over the union of their stage points, as GeoTransformer's histogram does.
    """
    probe = PyramidConfig(voxel_size, num_stages, (1,) * num_stages, init_radius_factor)
    counts: list[list[np.ndarray]] = [[] for _ in range(num_stages)]
    for cloud in clouds:
        for i, stage in enumerate(stage_points(cloud, probe)):
            counts[i].append(neighbor_counts(stage, stage, probe.stage_radius(i)))
    if not counts[0]:
        raise ValueError("no clouds to calibrate neighbour limits from")
    return tuple(calibrate_limit(np.concatenate(c), keep_ratio) for c in counts)

"""The up direction of a scan from a levelled sensor, to turn it upright before a model trained on
upright scans (the outdoor model: LiDAR sweeps differ from each other mainly by a yaw) reads it.

A LiDAR sweep's largest share of points lies on the ground, so the most common surface normal is
the up direction, up to sign. The sign puts the ground below the rest of the scene: the sensor
looks across the ground at what stands on it. A scan with no dominant normal direction (no ground
in view) gets no estimate and is left as it is.

Give it the scan on a voxel grid: in a raw sweep a point's nearest neighbours lie along its own
beam's ring, which tilts the normals (3 degrees on the real pair of ../shared, whose ground a
plane fit puts at 6.3 degrees; on a 0.5 m grid the estimate is 5.8-7.0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

# Normals from the k nearest neighbours of at most SAMPLE points (seeded), planar ones only.
SAMPLE = 8_000
NEIGHBOURS = 16
PLANARITY = 0.05  # smallest / middle eigenvalue of a neighbourhood below this: a surface
CANDIDATES = 256
SUPPORT_DEG = 10.0
MIN_SUPPORT = 0.1  # share of the planar normals that must agree with a direction
MAX_CLUSTERS = 3


@dataclass(frozen=True)
class UpEstimate:
    """up: (3,) unit vector in the cloud's frame; support: share of the planar normals within
    SUPPORT_DEG of it; tilt_deg: its angle from +z."""

    up: np.ndarray
    support: float

    @property
    def tilt_deg(self) -> float:
        return float(np.degrees(np.arccos(np.clip(self.up[2], -1.0, 1.0))))

    def levelling_rotation(self) -> np.ndarray:
        """(3, 3) the smallest rotation taking `up` to +z."""
        if self.up[2] < -1.0 + 1e-12:  # upside down: any half turn about a horizontal axis
            return np.diag([1.0, -1.0, -1.0])
        rotation, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [self.up])
        return rotation.as_matrix()


def surface_normals(points: np.ndarray, neighbours: int = NEIGHBOURS) -> tuple[np.ndarray, np.ndarray]:
    """(normals (N, 3) unit and unsigned, planar (N,) bool) of the points (N, 3): the normal of
    each point's k-neighbourhood, and whether that neighbourhood is a surface."""
    tree = cKDTree(points)
    _, index = tree.query(points, k=min(neighbours, len(points)))
    patches = points[index] - points[index].mean(axis=1, keepdims=True)
    values, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", patches, patches))  # ascending
    return vectors[:, :, 0], values[:, 0] < PLANARITY * np.maximum(values[:, 1], 1e-30)


def estimate_up(points: np.ndarray, seed: int = 0) -> UpEstimate | None:
    """The up direction of a scan (N, 3, on a voxel grid: see the module docstring) from a levelled
    sensor, or None when no normal direction is common enough (MIN_SUPPORT of the planar
    normals) to be the ground's.

    The most common normal directions are found greedily (at most MAX_CLUSTERS, each leaving out
    the normals of the ones before). Facades can rival the ground, so of those the one nearest
    the scan's thinnest axis wins: a scene from a levelled sensor spreads far more across the
    ground than up from it."""
    points = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    if len(points) > SAMPLE:
        points = points[rng.choice(len(points), SAMPLE, replace=False)]
    if len(points) < 3 * NEIGHBOURS:
        return None
    normals, planar = surface_normals(points)
    thinnest = np.linalg.eigh(np.cov((points - points.mean(axis=0)).T))[1][:, 0]
    points, normals = points[planar], normals[planar]
    if len(normals) < NEIGHBOURS:
        return None
    cosine = np.cos(np.radians(SUPPORT_DEG))
    free = np.ones(len(normals), dtype=bool)
    clusters = []
    for _ in range(MAX_CLUSTERS):
        pool = np.flatnonzero(free)
        if len(pool) < NEIGHBOURS:
            break
        candidates = normals[rng.choice(pool, min(CANDIDATES, len(pool)), replace=False)]
        support = (np.abs(candidates @ normals[free].T) > cosine).sum(axis=1)
        best = candidates[int(np.argmax(support))]
        agrees = free & (np.abs(normals @ best) > cosine)
        if agrees.mean() < MIN_SUPPORT:
            break
        # the principal direction of the agreeing normals (sign-free): a least-squares refinement
        clusters.append((np.linalg.eigh(normals[agrees].T @ normals[agrees])[1][:, -1], agrees))
        free &= ~agrees
    if not clusters:
        return None
    up, agrees = max(clusters, key=lambda cluster: abs(cluster[0] @ thinnest))
    # the ground lies below what stands on it: the other surfaces are mostly higher
    heights = points @ up
    if np.median(heights[~agrees]) < np.median(heights[agrees]):
        up = -up
    return UpEstimate(up / np.linalg.norm(up), float(agrees.mean()))

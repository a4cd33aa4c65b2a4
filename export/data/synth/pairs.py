"""Overlap of fragment pairs and selection into equal overlap bins.

Overlap follows Predator / GeoTransformer on 3DMatch: the share of source
points (2.5 cm fragments) that, moved by the ground truth, have a target
point within 3.75 cm (`amr.geometry.overlap_ratio`). It is not
symmetric; both directions are stored ("overlap" is the source's).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from amr.geometry import invert, overlap_ratio


def relative_transform(pose_source: np.ndarray, pose_target: np.ndarray) -> np.ndarray:
    """T_target_source = inv(W_target) @ W_source for fragment-to-scene poses W (4, 4)."""
    return invert(pose_target) @ np.asarray(pose_source, dtype=np.float64)


def boxes_meet(points_a: np.ndarray, points_b: np.ndarray, T_b_a: np.ndarray, margin: float) -> bool:
    """Cheap test: does the bounding box of a (moved into b) intersect b's, grown by margin?"""
    lo_a, hi_a = points_a.min(0), points_a.max(0)
    corners = np.array([[x, y, z] for x in (lo_a[0], hi_a[0]) for y in (lo_a[1], hi_a[1]) for z in (lo_a[2], hi_a[2])])
    moved = corners @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    lo_b, hi_b = points_b.min(0) - margin, points_b.max(0) + margin
    return bool(np.all(moved.max(0) >= lo_b) and np.all(moved.min(0) <= hi_b))


@dataclass
class OverlapBins:
    """Equal-width bins over [low, high] with a quota each, filled pair by pair.

    The quotas share `total` as evenly as possible (they differ by at most
    one); a scene may put at most `per_scene` pairs in one bin.
    """

    low: float
    high: float
    total: int
    bins: int = 8
    per_scene: int = 2
    counts: np.ndarray = field(init=False)
    quotas: np.ndarray = field(init=False)
    _scene_counts: dict = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        if not 0.0 <= self.low < self.high <= 1.0:
            raise ValueError(f"overlap range must satisfy 0 <= low < high <= 1, got [{self.low}, {self.high}]")
        if self.total < 1:
            raise ValueError("need at least one pair")
        self.bins = max(1, min(self.bins, self.total))
        marks = np.floor(np.arange(self.bins + 1) * self.total / self.bins).astype(int)
        self.quotas = np.diff(marks)
        self.counts = np.zeros(self.bins, dtype=int)

    @property
    def edges(self) -> np.ndarray:
        return np.linspace(self.low, self.high, self.bins + 1)

    def bin_of(self, overlap: float) -> int | None:
        if not self.low <= overlap <= self.high:
            return None
        width = (self.high - self.low) / self.bins
        return min(int((overlap - self.low) / width), self.bins - 1)

    def has_room(self, overlap: float, scene: str) -> bool:
        b = self.bin_of(overlap)
        return b is not None and self.counts[b] < self.quotas[b] and self._scene_counts.get((scene, b), 0) < self.per_scene

    def any_room_near(self, overlap: float, scene: str, slack: float) -> bool:
        """Could a pair whose estimated overlap is `overlap` (+- slack) still go somewhere?"""
        return any(self.has_room(float(np.clip(v, self.low, self.high)), scene)
                   for v in np.linspace(overlap - slack, overlap + slack, 5)
                   if self.low - slack <= v <= self.high + slack)

    def add(self, overlap: float, scene: str) -> int:
        b = self.bin_of(overlap)
        assert b is not None and self.has_room(overlap, scene)
        self.counts[b] += 1
        self._scene_counts[(scene, b)] = self._scene_counts.get((scene, b), 0) + 1
        return b

    @property
    def full(self) -> bool:
        return bool(np.all(self.counts >= self.quotas))


def estimate_candidates(points: list[np.ndarray], poses: list[np.ndarray], rng: np.random.Generator,
                        radius: float, n_estimate: int) -> list[tuple[int, int, float]]:
    """Candidate pairs (source, target, estimated overlap) among a scene's fragments, in a random order.

    Both directions of a fragment pair are candidates (overlap is not
    symmetric; the selection takes at most one of them); the overlap is
    estimated on n_estimate random source points.
    """
    n = len(points)
    trees = [cKDTree(p) for p in points]
    subsets = [p[rng.choice(len(p), size=min(n_estimate, len(p)), replace=False)] for p in points]
    out = []
    for i in range(n):
        for j in range(i + 1, n):
            T = relative_transform(poses[i], poses[j])
            if not boxes_meet(points[i], points[j], T, radius):
                continue
            for src, tgt, T_ts in ((i, j, T), (j, i, invert(T))):
                est = overlap_ratio(subsets[src], points[tgt], T_ts, radius, tgt_tree=trees[tgt])
                if est > 0.0:
                    out.append((src, tgt, est))
    order = rng.permutation(len(out))
    return [out[k] for k in order]


def exact_overlaps(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, radius: float,
                   src_tree: cKDTree | None = None, tgt_tree: cKDTree | None = None) -> tuple[float, float]:
    """(share of source points near the target, share of target points near the source) under T."""
    forward = overlap_ratio(src, tgt, T, radius, tgt_tree=tgt_tree)
    backward = overlap_ratio(tgt, src, invert(T), radius, tgt_tree=src_tree)
    return forward, backward

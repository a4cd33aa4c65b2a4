"""Parameters of the classical baselines (FPFH + RANSAC / FGR, then ICP / VGICP).

Every distance is a multiple of `voxel_size`, so one config serves any unit
(metres, millimetres) and any scale: set `voxel_size` for the data and keep
the factors.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

ICP_KINDS = ("point_to_plane", "point_to_point")
NORMAL_ORIENTATIONS = ("none", "origin")


@dataclass(frozen=True)
class ClassicalConfig:
    """FPFH features, global registration and local refinement, distances relative to the voxel.

    Defaults: chosen once by `bench/tune_baselines.py` on the validation pairs
    (4 7-Scenes redkitchen Kinect pairs, each source given a seeded random
    rotation, voxel 0.025 m; 22 Stanford Bunny pairs, voxel 0.002 m, picked by
    the same script from 0.002 / 0.0025 / 0.003); success = RRE < 15 deg and
    RTE < 12 voxels. The tables are in `bench/tune_baselines.out.txt`. Command:

        OMP_NUM_THREADS=1 nice .venv/bin/python bench/tune_baselines.py

    Reasons, per group:
    - FPFH radius 7.5 voxels (225 neighbours at most, i.e. the cap grows with the
      radius squared: with Open3D's 100 the cap, not the radius, sets the support
      beyond ~5.6 voxels), RANSAC distance 2 voxels, 100k iterations, confidence
      0.999: every cell of the grid registers the 4 Kinect pairs; on the bunny
      radius 7.5 registers 22/22 at every distance 1 / 1.5 / 2, radius 5 loses a
      pair at distance 1, radius 10 loses 2-4 (there Open3D dropped the mutual
      filter on several pairs: under 10% of the points had a mutual match).
      Distance 2 won the tie-break on robustness (its radius column lost fewest
      pairs). 1M iterations rescued no pair (early stopping at confidence 0.999
      keeps its median cost at 1-2x, not 10x), so 100k stays.
    - normals from 2 voxels / 30 neighbours: Open3D's recipe, not tuned.
      normal_orientation "origin" registered the same pairs ~1.5-2x faster, but it
      assumes sensor-frame scans, so the default makes no such assumption.
    - FGR distance 0.5 voxel, 64 iterations (Open3D's defaults): 0.5 and 1.0 tie;
      FGR + ICP registers 4/4 Kinect but only 16-18/22 bunny pairs (RANSAC 22/22).
    - ICP point-to-plane, 1 voxel: from the RANSAC estimates it is the most accurate
      gate (median RRE 0.28 deg Kinect, 0.14 deg bunny, vs 0.34 / 0.20 at 2 voxels)
      and, started from the ground truth turned by up to 10 deg and shifted by 4
      voxels, it returned all 26 pairs to RRE < 1 deg and RTE < 1 voxel (2 voxels:
      23-24, 3 voxels: 18; the wide gates settle on biased minima).
    - VGICP distance 2 voxels (1 and 2 capture all 26 pairs, 2 is slightly more
      accurate); its voxel map cell of 2 sampling voxels is not tuned (small_gicp's
      own example uses 4: 1.0 over 0.25).

    Fields (distances in voxels unless stated otherwise):
        voxel_size: sampling voxel edge, in the units of the data (0.025 m = 3DMatch).
        normal_radius_factor, normal_max_nn: hybrid search for normal estimation.
        normal_orientation: "none" (Open3D's arbitrary sign, makes no assumption about
            the sensor) or "origin" (flip normals towards (0, 0, 0), right for scans
            given in their sensor's frame).
        feature_radius_factor, feature_max_nn: hybrid search for FPFH (33 bins).
        ransac_distance_factor: inlier distance of RANSAC and of its distance checker.
        ransac_max_iterations, ransac_confidence: Open3D's RANSACConvergenceCriteria.
        ransac_n: correspondences per hypothesis (3 is the minimum for a rigid fit).
        ransac_mutual_filter: keep only mutual nearest neighbours in feature space.
        ransac_edge_length_checker: similarity of edge lengths between the two triangles.
        fgr_distance_factor, fgr_iterations, fgr_tuple_scale, fgr_max_tuple_count: Open3D FGR.
        icp_distance_factor, icp_max_iterations, icp_kind: Open3D ICP refinement.
        gicp_distance_factor, gicp_voxel_resolution_factor, gicp_max_iterations: small_gicp VGICP.
        seed: seeds Open3D's RANSAC so runs repeat.
        num_threads: threads for Open3D and small_gicp; 0 = the library default (all cores).
            Open3D's limit is process-wide; it is set for each call and restored after.
            RANSAC repeats bit for bit (same seed) only with 1 thread, hence the default.
        min_points: fewest points a cloud may have after voxel sampling.
    """

    voxel_size: float = 0.025
    normal_radius_factor: float = 2.0
    normal_max_nn: int = 30
    normal_orientation: str = "none"
    feature_radius_factor: float = 7.5
    feature_max_nn: int = 225
    ransac_distance_factor: float = 2.0
    ransac_max_iterations: int = 100_000
    ransac_confidence: float = 0.999
    ransac_n: int = 3
    ransac_mutual_filter: bool = True
    ransac_edge_length_checker: float = 0.9
    fgr_distance_factor: float = 0.5
    fgr_iterations: int = 64
    fgr_tuple_scale: float = 0.95
    fgr_max_tuple_count: int = 1000
    icp_distance_factor: float = 1.0
    icp_max_iterations: int = 50
    icp_kind: str = "point_to_plane"
    gicp_distance_factor: float = 2.0
    gicp_voxel_resolution_factor: float = 2.0
    gicp_max_iterations: int = 30
    seed: int = 0
    num_threads: int = 1
    min_points: int = 10

    def __post_init__(self) -> None:
        positive = (
            "voxel_size",
            "normal_radius_factor",
            "feature_radius_factor",
            "ransac_distance_factor",
            "fgr_distance_factor",
            "icp_distance_factor",
            "gicp_distance_factor",
            "gicp_voxel_resolution_factor",
        )
        for name in positive:
            value = getattr(self, name)
            if not (value > 0 and value < float("inf")):
                raise ValueError(f"ClassicalConfig.{name} must be positive and finite, got {value}")
        at_least_one = (
            "normal_max_nn",
            "feature_max_nn",
            "ransac_max_iterations",
            "fgr_iterations",
            "fgr_max_tuple_count",
            "icp_max_iterations",
            "gicp_max_iterations",
        )
        for name in at_least_one:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ClassicalConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.ransac_n < 3:
            raise ValueError(f"ClassicalConfig.ransac_n must be >= 3, got {self.ransac_n}")
        if self.min_points < 3:
            raise ValueError(f"ClassicalConfig.min_points must be >= 3, got {self.min_points}")
        if not 0.0 < self.ransac_confidence < 1.0:
            raise ValueError(
                f"ClassicalConfig.ransac_confidence must be in (0, 1), got {self.ransac_confidence}"
            )
        if not 0.0 < self.ransac_edge_length_checker < 1.0:
            raise ValueError(
                "ClassicalConfig.ransac_edge_length_checker must be in (0, 1), "
                f"got {self.ransac_edge_length_checker}"
            )
        if not 0.0 < self.fgr_tuple_scale < 1.0:
            raise ValueError(
                f"ClassicalConfig.fgr_tuple_scale must be in (0, 1), got {self.fgr_tuple_scale}"
            )
        if self.icp_kind not in ICP_KINDS:
            raise ValueError(
                f"ClassicalConfig.icp_kind must be one of {ICP_KINDS}, got {self.icp_kind!r}"
            )
        if self.normal_orientation not in NORMAL_ORIENTATIONS:
            raise ValueError(
                f"ClassicalConfig.normal_orientation must be one of {NORMAL_ORIENTATIONS}, "
                f"got {self.normal_orientation!r}"
            )
        if self.num_threads < 0:
            raise ValueError(f"ClassicalConfig.num_threads must be >= 0, got {self.num_threads}")

    # Distances in the data's units.
    @property
    def normal_radius(self) -> float:
        return self.normal_radius_factor * self.voxel_size

    @property
    def feature_radius(self) -> float:
        return self.feature_radius_factor * self.voxel_size

    @property
    def ransac_distance(self) -> float:
        return self.ransac_distance_factor * self.voxel_size

    @property
    def fgr_distance(self) -> float:
        return self.fgr_distance_factor * self.voxel_size

    @property
    def icp_distance(self) -> float:
        return self.icp_distance_factor * self.voxel_size

    @property
    def gicp_distance(self) -> float:
        return self.gicp_distance_factor * self.voxel_size

    @property
    def gicp_voxel_resolution(self) -> float:
        return self.gicp_voxel_resolution_factor * self.voxel_size

    def replace(self, **changes: Any) -> ClassicalConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_options(cls, options: Any) -> ClassicalConfig:
        """From a `amr.evaluation.methods.MethodOptions`-like object.

        Takes `voxel_size` and `seed`, then any key of `options.extra` that names a
        field of this config (for example `feature_radius_factor`); other extra keys
        are left to the caller.
        """
        fields = {f.name for f in dataclasses.fields(cls)}
        changes: dict[str, Any] = {
            "voxel_size": options.sampling_voxel,
            "seed": int(options.seed),
        }
        extra = getattr(options, "extra", None) or {}
        changes.update({key: value for key, value in extra.items() if key in fields})
        return cls(**changes)

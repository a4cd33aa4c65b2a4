"""Classical registration baselines: FPFH + RANSAC or FGR (Open3D), then ICP (Open3D) or VGICP (small_gicp).

Conventions: points are (N, 3) arrays in the data's units; a transform is a
(4, 4) float64 matrix mapping source points into the target frame,
p_tgt = R @ p_src + t. Every distance comes from `ClassicalConfig` as a
multiple of its voxel size. Info dicts hold only JSON-serialisable ints and
floats (a few dozen at most), never arrays.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import open3d as o3d

from ..geometry.subsampling import grid_subsample
from ..geometry.transforms import check_rigid
from ..options import REFINE_METHODS as RUNTIME_REFINE_METHODS
from .config import ClassicalConfig

_reg = o3d.pipelines.registration

GLOBAL_METHODS = ("ransac", "fgr")
# the classical pipeline refines like the runtime does (amr.options.REFINE_METHODS), or not at all
REFINE_METHODS = (None, *RUNTIME_REFINE_METHODS)

# small_gicp is optional (`pip install small-gicp`, the project's extra "gicp"); imported only when used.
GICP_AVAILABLE = importlib.util.find_spec("small_gicp") is not None


@dataclass(frozen=True, eq=False)
class Features:
    """One cloud prepared for the baselines; depends on the cloud and the config only, so cache it per scan.

    points: (M, 3) float64 barycentres of the occupied voxels (voxel_size), in the data's units.
    normals: (M, 3) float64 unit normals (sign arbitrary unless config.normal_orientation="origin").
    fpfh: (M, 33) float64 FPFH descriptors (Open3D, rows = points).
    voxel_size: the voxel the points were sampled at, in the data's units.
    num_input_points: N, the size of the cloud before sampling.
    time_s: seconds spent in `preprocess`.
    """

    points: np.ndarray
    normals: np.ndarray
    fpfh: np.ndarray
    voxel_size: float
    num_input_points: int
    time_s: float = 0.0
    _pcd: Any = field(default=None, repr=False)
    _feature: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        m = len(self.points)
        if (
            self.points.shape != (m, 3)
            or self.normals.shape != (m, 3)
            or self.fpfh.shape != (m, 33)
        ):
            raise ValueError(
                "Features need points (M, 3), normals (M, 3) and fpfh (M, 33); got "
                f"{self.points.shape}, {self.normals.shape}, {self.fpfh.shape}"
            )

    def __len__(self) -> int:
        return len(self.points)

    def point_cloud(self) -> o3d.geometry.PointCloud:
        """The Open3D cloud (points + normals); built once, shared, do not modify."""
        if self._pcd is None:
            object.__setattr__(self, "_pcd", _to_pcd(self.points, self.normals))
        return self._pcd

    def feature(self) -> Any:
        """The Open3D `Feature` (33, M); built once, shared, do not modify."""
        if self._feature is None:
            feature = _reg.Feature()
            feature.data = np.ascontiguousarray(self.fpfh.T, dtype=np.float64)
            object.__setattr__(self, "_feature", feature)
        return self._feature


# --------------------------------------------------------------------------- helpers


@contextlib.contextmanager
def _quiet_open3d() -> Iterator[None]:
    """Open3D prints warnings on stdout (a CLI's JSON output among them): keep only errors while we call it."""
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        yield


@contextlib.contextmanager
def _open3d_threads(num_threads: int) -> Iterator[None]:
    """Bounds Open3D's threads for the duration (the limit is process-wide in Open3D), then restores it.

    0 leaves the limit as it is; so does an Open3D without `utility.set_max_threads` (before 0.20).
    """
    set_max = getattr(o3d.utility, "set_max_threads", None)
    get_max = getattr(o3d.utility, "get_max_threads", None)
    if num_threads <= 0 or set_max is None or get_max is None:
        yield
        return
    previous = int(get_max())
    set_max(int(num_threads))
    try:
        yield
    finally:
        set_max(previous)


def _check_points(points: Any, name: str, min_points: int) -> np.ndarray:
    """Validates a cloud: (N, 3), finite, N >= min_points; returns it as float64."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array of points, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.number):
        raise ValueError(f"{name} must hold numbers, got dtype {array.dtype}")
    if len(array) < min_points:
        raise ValueError(
            f"{name} has {len(array)} points; the classical baselines need at least {min_points}"
        )
    array = array.astype(np.float64, copy=False)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} holds NaN or infinite coordinates")
    return array


def _to_pcd(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    pcd = o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    )
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pcd


def _as_features(cloud: np.ndarray | Features, config: ClassicalConfig, name: str) -> Features:
    """Features as given (checked against the config's voxel) or computed from raw points."""
    if isinstance(cloud, Features):
        if not np.isclose(cloud.voxel_size, config.voxel_size, rtol=1e-9, atol=0.0):
            raise ValueError(
                f"{name} features were sampled at voxel {cloud.voxel_size}, "
                f"but the config's voxel_size is {config.voxel_size}"
            )
        return cloud
    return preprocess(cloud, config, name=name)


def _downsample(points: np.ndarray, config: ClassicalConfig, name: str) -> np.ndarray:
    down = grid_subsample(points, config.voxel_size)
    if len(down) < config.min_points:
        raise ValueError(
            f"{name} keeps {len(down)} points after voxel sampling at {config.voxel_size} "
            f"(from {len(points)}); at least {config.min_points} are needed. "
            "Is voxel_size given in the units of the points?"
        )
    return down


def _estimate_normals(pcd: o3d.geometry.PointCloud, config: ClassicalConfig) -> None:
    pcd.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(
            radius=config.normal_radius, max_nn=int(config.normal_max_nn)
        )
    )
    if config.normal_orientation == "origin":
        pcd.orient_normals_towards_camera_location(np.zeros(3))


def _registration_info(result: Any, prefix: str, elapsed: float) -> dict[str, float | int]:
    return {
        f"{prefix}_fitness": float(result.fitness),
        f"{prefix}_inlier_rmse": float(result.inlier_rmse),
        f"{prefix}_correspondences": int(len(result.correspondence_set)),
        f"time_{prefix}_s": float(elapsed),
    }


# --------------------------------------------------------------------------- stages


def preprocess(points: np.ndarray, config: ClassicalConfig, name: str = "points") -> Features:
    """Voxel sampling, normals and FPFH of one cloud.

    Args:
        points: (N, 3) coordinates in the data's units, finite, N >= config.min_points.
        config: voxel_size and the normal / feature searches (radius = factor * voxel).
        name: how error messages call the cloud.

    Returns:
        `Features` with M <= N points (grid barycentres at config.voxel_size, the
        service's `grid_subsample`), normals (M, 3) and FPFH (M, 33).

    Raises:
        ValueError: not (N, 3), non-finite, or fewer than config.min_points points
        before or after sampling.
    """
    start = time.perf_counter()
    points = _check_points(points, name, config.min_points)
    down = _downsample(points, config, name)
    with _open3d_threads(config.num_threads):
        pcd = _to_pcd(down)
        _estimate_normals(pcd, config)
        feature = _reg.compute_fpfh_feature(
            pcd,
            o3d.geometry.KDTreeSearchParamHybrid(
                radius=config.feature_radius, max_nn=int(config.feature_max_nn)
            ),
        )
    fpfh = np.asarray(feature.data, dtype=np.float64).T.copy()
    return Features(
        points=down,
        normals=np.asarray(pcd.normals, dtype=np.float64).copy(),
        fpfh=fpfh,
        voxel_size=float(config.voxel_size),
        num_input_points=int(len(points)),
        time_s=float(time.perf_counter() - start),
        _pcd=pcd,
        _feature=feature,
    )


def fpfh_ransac(
    src: np.ndarray | Features, tgt: np.ndarray | Features, config: ClassicalConfig
) -> tuple[np.ndarray, dict[str, float | int]]:
    """Global registration by RANSAC on FPFH matches (Open3D), seeded by config.seed.

    Args:
        src, tgt: `Features` from `preprocess` (same config) or raw (N, 3) points.
        config: ransac_* fields; mutual filter, edge-length checker and a distance
            checker at ransac_distance_factor * voxel_size. Open3D drops the mutual
            filter by itself (its warning is silenced here) when fewer than 10% of the
            source points have a mutual match; that happened on the bunny at radius 10.

    Returns:
        (4, 4) float64 transform source -> target (identity if RANSAC found nothing),
        and info: ransac_fitness (inlier share of the sampled source points),
        ransac_inlier_rmse (data units), ransac_correspondences (inlier count),
        time_ransac_s. Repeats exactly for the same seed with num_threads = 1 only
        (with more threads the result may change from run to run).
    """
    src_f = _as_features(src, config, "source")
    tgt_f = _as_features(tgt, config, "target")
    distance = config.ransac_distance
    checkers = [
        _reg.CorrespondenceCheckerBasedOnEdgeLength(float(config.ransac_edge_length_checker)),
        _reg.CorrespondenceCheckerBasedOnDistance(distance),
    ]
    criteria = _reg.RANSACConvergenceCriteria(
        int(config.ransac_max_iterations), float(config.ransac_confidence)
    )
    start = time.perf_counter()
    with _open3d_threads(config.num_threads), _quiet_open3d():
        o3d.utility.random.seed(int(config.seed))
        result = _reg.registration_ransac_based_on_feature_matching(
            src_f.point_cloud(),
            tgt_f.point_cloud(),
            src_f.feature(),
            tgt_f.feature(),
            bool(config.ransac_mutual_filter),
            distance,
            _reg.TransformationEstimationPointToPoint(False),
            int(config.ransac_n),
            checkers,
            criteria,
        )
    elapsed = time.perf_counter() - start
    return np.array(result.transformation, dtype=np.float64), _registration_info(
        result, "ransac", elapsed
    )


def fgr(
    src: np.ndarray | Features, tgt: np.ndarray | Features, config: ClassicalConfig
) -> tuple[np.ndarray, dict[str, float | int]]:
    """Global registration by Fast Global Registration (Zhou et al. 2016) on FPFH matches (Open3D).

    Args:
        src, tgt: `Features` from `preprocess` (same config) or raw (N, 3) points.
        config: fgr_* fields; maximum correspondence distance fgr_distance_factor * voxel_size.

    Returns:
        (4, 4) float64 transform source -> target and info: fgr_fitness, fgr_inlier_rmse,
        fgr_correspondences (evaluated at the FGR distance), time_fgr_s.
    """
    src_f = _as_features(src, config, "source")
    tgt_f = _as_features(tgt, config, "target")
    option = _reg.FastGlobalRegistrationOption(
        division_factor=1.4,
        use_absolute_scale=False,
        decrease_mu=True,
        maximum_correspondence_distance=config.fgr_distance,
        iteration_number=int(config.fgr_iterations),
        tuple_scale=float(config.fgr_tuple_scale),
        maximum_tuple_count=int(config.fgr_max_tuple_count),
        tuple_test=True,
    )
    start = time.perf_counter()
    with _open3d_threads(config.num_threads), _quiet_open3d():
        o3d.utility.random.seed(int(config.seed))
        result = _reg.registration_fgr_based_on_feature_matching(
            src_f.point_cloud(), tgt_f.point_cloud(), src_f.feature(), tgt_f.feature(), option
        )
    elapsed = time.perf_counter() - start
    return np.array(result.transformation, dtype=np.float64), _registration_info(
        result, "fgr", elapsed
    )


def _sampled_cloud(
    cloud: np.ndarray | Features, config: ClassicalConfig, name: str, with_normals: bool
) -> o3d.geometry.PointCloud:
    """Open3D cloud at the config's voxel: a Features' own cloud, or raw points sampled here."""
    if isinstance(cloud, Features):
        return _as_features(cloud, config, name).point_cloud()
    points = _downsample(_check_points(cloud, name, config.min_points), config, name)
    pcd = _to_pcd(points)
    if with_normals:
        _estimate_normals(pcd, config)
    return pcd


def icp_refine(
    src_points: np.ndarray | Features,
    tgt_points: np.ndarray | Features,
    init: np.ndarray,
    config: ClassicalConfig,
) -> tuple[np.ndarray, dict[str, float | int]]:
    """Local refinement by ICP (Open3D), on the clouds sampled at config.voxel_size.

    Args:
        src_points, tgt_points: raw (N, 3) points (sampled here, target normals estimated
            here) or `Features` (their sampled points and normals are reused).
        init: (4, 4) initial transform source -> target.
        config: icp_kind ("point_to_plane" | "point_to_point"), icp_max_iterations and the
            correspondence distance icp_distance_factor * voxel_size.

    Returns:
        (4, 4) float64 refined transform and info: icp_fitness (share of sampled source
        points with a target point within the distance), icp_inlier_rmse (data units),
        icp_correspondences, time_icp_s.
    """
    init = check_rigid(init, "init")
    start = time.perf_counter()
    point_to_plane = config.icp_kind == "point_to_plane"
    with _open3d_threads(config.num_threads):
        src_pcd = _sampled_cloud(src_points, config, "source", with_normals=False)
        tgt_pcd = _sampled_cloud(tgt_points, config, "target", with_normals=point_to_plane)
        estimation = (
            _reg.TransformationEstimationPointToPlane()
            if point_to_plane
            else _reg.TransformationEstimationPointToPoint(False)
        )
        criteria = _reg.ICPConvergenceCriteria(
            relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=int(config.icp_max_iterations)
        )
        result = _reg.registration_icp(
            src_pcd, tgt_pcd, config.icp_distance, init, estimation, criteria
        )
    elapsed = time.perf_counter() - start
    return np.array(result.transformation, dtype=np.float64), _registration_info(
        result, "icp", elapsed
    )


def _import_small_gicp() -> Any:
    try:
        import small_gicp
    except ImportError as error:
        raise ImportError(
            "gicp_refine needs the optional package small_gicp: "
            "pip install 'small-gicp>=1.0' (or the project's extra: pip install '.[gicp]')"
        ) from error
    return small_gicp


def gicp_refine(
    src_points: np.ndarray | Features,
    tgt_points: np.ndarray | Features,
    init: np.ndarray,
    config: ClassicalConfig,
) -> tuple[np.ndarray, dict[str, float | int]]:
    """Local refinement by voxelised GICP (small_gicp VGICP, Koide et al.).

    Args:
        src_points, tgt_points: raw (N, 3) points or `Features` (their sampled points are
            used); small_gicp samples them (again) at config.voxel_size and estimates
            covariances from 10 neighbours.
        init: (4, 4) initial transform source -> target.
        config: gicp_voxel_resolution_factor (voxel map cell, in voxels),
            gicp_distance_factor, gicp_max_iterations, num_threads.

    Returns:
        (4, 4) float64 refined transform and info: gicp_fitness (inliers / sampled source
        points), gicp_inliers, gicp_error (final cost), gicp_iterations,
        gicp_converged (0 / 1), time_gicp_s.

    Raises:
        ImportError: small_gicp is not installed (see GICP_AVAILABLE).
    """
    small_gicp = _import_small_gicp()
    init = check_rigid(init, "init")
    src = src_points.points if isinstance(src_points, Features) else src_points
    tgt = tgt_points.points if isinstance(tgt_points, Features) else tgt_points
    src = _check_points(src, "source", config.min_points)
    tgt = _check_points(tgt, "target", config.min_points)
    threads = int(config.num_threads) if config.num_threads > 0 else (os.cpu_count() or 1)
    start = time.perf_counter()
    src_cloud, _ = small_gicp.preprocess_points(
        src, downsampling_resolution=config.voxel_size, num_neighbors=10, num_threads=threads
    )
    tgt_cloud, _ = small_gicp.preprocess_points(
        tgt, downsampling_resolution=config.voxel_size, num_neighbors=10, num_threads=threads
    )
    for cloud, name in ((src_cloud, "source"), (tgt_cloud, "target")):
        if cloud.size() < config.min_points:
            raise ValueError(
                f"{name} keeps {cloud.size()} points after small_gicp's sampling at "
                f"{config.voxel_size}; at least {config.min_points} are needed"
            )
    voxel_map = small_gicp.GaussianVoxelMap(config.gicp_voxel_resolution)
    voxel_map.insert(tgt_cloud)
    result = small_gicp.align(
        voxel_map,
        src_cloud,
        init_T_target_source=init,
        max_correspondence_distance=config.gicp_distance,
        num_threads=threads,
        max_iterations=int(config.gicp_max_iterations),
    )
    elapsed = time.perf_counter() - start
    inliers = int(result.num_inliers)
    info: dict[str, float | int] = {
        "gicp_fitness": float(inliers / max(src_cloud.size(), 1)),
        "gicp_inliers": inliers,
        "gicp_error": float(result.error),
        "gicp_iterations": int(result.iterations),
        "gicp_converged": int(bool(result.converged)),
        "time_gicp_s": float(elapsed),
    }
    return np.array(result.T_target_source, dtype=np.float64), info


# --------------------------------------------------------------------------- pipeline


@dataclass(frozen=True)
class ClassicalPipeline:
    """Global registration (`"ransac"` | `"fgr"`) then an optional refinement (None | `"icp"` | `"gicp"`).

    Call it on two clouds (raw (N, 3) points or cached `Features`):
    `transform, info = ClassicalPipeline(config, "ransac", "icp")(src, tgt)`.
    info: time_preprocess_s, time_<stage>_s, time_total_s, num_source_points and
    num_target_points (after sampling), and each stage's own figures
    (<stage>_fitness, <stage>_correspondences, ...); ints and floats only.
    """

    config: ClassicalConfig = field(default_factory=ClassicalConfig)
    global_method: str = "ransac"
    refine: str | None = "icp"

    def __post_init__(self) -> None:
        if self.global_method not in GLOBAL_METHODS:
            raise ValueError(
                f"global_method must be one of {GLOBAL_METHODS}, got {self.global_method!r}"
            )
        if self.refine not in REFINE_METHODS:
            raise ValueError(f"refine must be one of {REFINE_METHODS}, got {self.refine!r}")
        if self.refine == "gicp":
            _import_small_gicp()

    def preprocess(self, points: np.ndarray, name: str = "points") -> Features:
        """`preprocess(points, self.config)`: cache the result per scan and pass it to `register`."""
        return preprocess(points, self.config, name=name)

    def register(
        self, src: np.ndarray | Features, tgt: np.ndarray | Features
    ) -> tuple[np.ndarray, dict[str, float | int]]:
        """(4, 4) float64 transform source -> target and the info dict (see the class)."""
        start = time.perf_counter()
        src_f = _as_features(src, self.config, "source")
        tgt_f = _as_features(tgt, self.config, "target")
        # Preprocessing of cached features costs nothing now; report what was spent here.
        time_preprocess = (0.0 if isinstance(src, Features) else src_f.time_s) + (
            0.0 if isinstance(tgt, Features) else tgt_f.time_s
        )
        info: dict[str, float | int] = {
            "num_source_points": len(src_f),
            "num_target_points": len(tgt_f),
            "time_preprocess_s": float(time_preprocess),
        }
        global_stage = fpfh_ransac if self.global_method == "ransac" else fgr
        transform, global_info = global_stage(src_f, tgt_f, self.config)
        info.update(global_info)
        if self.refine == "icp":
            transform, refine_info = icp_refine(src_f, tgt_f, transform, self.config)
            info.update(refine_info)
        elif self.refine == "gicp":
            transform, refine_info = gicp_refine(src_f, tgt_f, transform, self.config)
            info.update(refine_info)
        info["time_total_s"] = float(time.perf_counter() - start)
        return transform, info

    __call__ = register


def register_classical(
    src_points: np.ndarray | Features,
    tgt_points: np.ndarray | Features,
    config: ClassicalConfig | None = None,
    global_method: str = "ransac",
    refine: str | None = "icp",
) -> tuple[np.ndarray, dict[str, float | int]]:
    """One-call form of `ClassicalPipeline(config, global_method, refine)(src_points, tgt_points)`."""
    return ClassicalPipeline(config or ClassicalConfig(), global_method, refine)(
        src_points, tgt_points
    )

"""Statistics of fragments, to compare synthetic ones with real Kinect scans (docs/DATA.md).

Per fragment (points at 2.5 cm, in the frame of the camera that took them):
- points: number of points;
- extent: bounding-box diagonal (m), and the three principal extents
  (2 * std along the principal axes);
- range: median distance of the points from the camera centre (the origin);
- surface variation (Pauly et al. 2002) of each point's k = 20 nearest
  neighbours, lambda_min / (lambda_1 + lambda_2 + lambda_3) of their
  covariance: 0 on a plane, 1/3 for isotropic scatter. A point is planar
  when it is below PLANAR (0.02), an edge / clutter point above CURVED (0.08);
- normal spread: the share of points whose normal lies within 10 degrees of
  one of the fragment's three dominant orthogonal directions (walls, floor:
  the "Manhattan" share).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from amr.geometry import grid_subsample

K_NEIGHBOURS = 20
PLANAR = 0.02
CURVED = 0.08


def local_pca(points: np.ndarray, k: int = K_NEIGHBOURS) -> tuple[np.ndarray, np.ndarray]:
    """Per point: surface variation (N,) and unit normal (N, 3) from its k nearest neighbours."""
    points = np.asarray(points, dtype=np.float64)
    k = min(k, len(points))
    _, nbr = cKDTree(points).query(points, k=k)
    local = points[nbr] - points[nbr].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", local, local) / k
    evals, evecs = np.linalg.eigh(cov)
    variation = evals[:, 0] / np.maximum(evals.sum(axis=1), 1e-15)
    return variation, evecs[:, :, 0]


def manhattan_share(normals: np.ndarray, tol_deg: float = 10.0, candidates: int = 300, seed: int = 0) -> float:
    """Share of normals within tol of one of three orthogonal directions fitted to them.

    The first direction is the candidate (one of the normals) with the most
    normals within tol of it; the second the same among the normals
    perpendicular to it; the third their cross product.
    """
    if len(normals) < 10:
        return float("nan")
    rng = np.random.default_rng(seed)
    cos_tol, sin_tol = np.cos(np.deg2rad(tol_deg)), np.sin(np.deg2rad(tol_deg))
    probe = normals[rng.choice(len(normals), size=min(candidates, len(normals)), replace=False)]
    a = probe[np.argmax((np.abs(probe @ normals.T) > cos_tol).sum(axis=1))]
    side = probe[np.abs(probe @ a) < sin_tol]
    if len(side) == 0:
        return float(np.mean(np.abs(normals @ a) > cos_tol))
    side = side - np.outer(side @ a, a)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    b = side[np.argmax((np.abs(side @ normals.T) > cos_tol).sum(axis=1))]
    c = np.cross(a, b)
    best = np.max(np.abs(normals @ np.stack([a, b, c], axis=1)), axis=1)
    return float(np.mean(best > cos_tol))


def fragment_statistics(points: np.ndarray) -> dict[str, float]:
    """Figures of one fragment (N, 3) in its camera frame; see the module docstring."""
    points = np.asarray(points, dtype=np.float64)
    variation, normals = local_pca(points)
    centred = points - points.mean(axis=0)
    spread = 2.0 * np.sqrt(np.maximum(np.linalg.eigvalsh(centred.T @ centred / len(points)), 0.0))[::-1]
    return {
        "points": float(len(points)),
        "bbox_diagonal_m": float(np.linalg.norm(points.max(0) - points.min(0))),
        "extent_1_m": float(spread[0]),
        "extent_2_m": float(spread[1]),
        "extent_3_m": float(spread[2]),
        "median_range_m": float(np.median(np.linalg.norm(points, axis=1))),
        "planar_share": float(np.mean(variation < PLANAR)),
        "curved_share": float(np.mean(variation > CURVED)),
        "median_variation": float(np.median(variation)),
        "manhattan_share": manhattan_share(normals),
    }


def summarize(rows: list[dict[str, float]]) -> dict[str, tuple[float, float, float, float]]:
    """Per key: (mean, 10th percentile, median, 90th percentile) over fragments."""
    keys = rows[0].keys()
    return {k: (float(np.mean([r[k] for r in rows])),
                *(float(np.percentile([r[k] for r in rows], q)) for q in (10, 50, 90))) for k in keys}


# ----------------------------------------------------------------- real Kinect frames

REAL_DIR = Path("/work/shared/data/real/7scenes_redkitchen_kinect_frames")


def read_kinect_frame(folder: Path, index: int, min_range: float = 0.3, max_range: float = 4.0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Back-projected points (N, 3) of rgbd-frames/frame-XXXXXX.depth.png in its camera, and its pose (4, 4)."""
    import open3d as o3d

    folder = Path(folder)
    K = np.loadtxt(folder / "camera-intrinsics.txt")
    depth = np.asarray(o3d.io.read_image(str(folder / "rgbd-frames" / f"frame-{index:06d}.depth.png")))
    z = depth.astype(np.float64) / 1000.0
    v, u = np.nonzero((z >= min_range) & (z <= max_range))
    zz = z[v, u]
    pts = np.stack([(u - K[0, 2]) * zz / K[0, 0], (v - K[1, 2]) * zz / K[1, 1], zz], axis=1)
    pose = np.loadtxt(folder / "rgbd-frames" / f"frame-{index:06d}.pose.txt")
    return pts, pose


THREEDMATCH_TSDF = {"voxel": 0.006, "truncation": 0.03, "min_weight": 2.0,
                    "crop": (-1.5, 1.5, -1.5, 1.5, 0.5, 3.5)}  # 3dmatch-toolbox depth-fusion/demo.cu


def real_kinect_fragment(folder: Path = REAL_DIR, frames=range(8, 58), voxel: float = 0.025,
                         fusion: str = "tsdf", min_observations: int = 2, tsdf: dict | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Real Kinect frames fused in the first frame's camera, voxelised like the synthetic fragments.

    fusion="tsdf" follows the 3DMatch toolbox (TSDF of 6 mm voxels, 3 cm
    truncation, the 3 m cube 0.5-3.5 m in front of the first camera), so the
    50 frames 8-57 of 7-Scenes redkitchen seq-01 give about 3DMatch's
    redkitchen cloud_bin_0 (its frames 0-49); fusion="points" accumulates
    the raw returns (voxels with fewer than min_observations returns dropped).
    tsdf overrides entries of THREEDMATCH_TSDF (voxel, truncation, min_weight, crop).

    Returns the points (N, 3) and the first frame's camera-to-world pose (4, 4).
    """
    frames = list(frames)
    first_pose = None
    clouds, cams = [], []
    for k in frames:
        pts, pose = read_kinect_frame(folder, k)
        if first_pose is None:
            first_pose = pose
        T = np.linalg.inv(first_pose) @ pose
        clouds.append(pts @ T[:3, :3].T + T[:3, 3])
        cams.append(T)
    if fusion == "points":
        pts = np.concatenate(clouds)
        centres, inverse = grid_subsample(pts, voxel, return_inverse=True)
        counts = np.bincount(inverse, minlength=len(centres))
        return centres[counts >= min_observations], first_pose
    import open3d as o3d
    import open3d.core as o3c

    p = {**THREEDMATCH_TSDF, **(tsdf or {})}
    K = np.loadtxt(Path(folder) / "camera-intrinsics.txt")
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32), attr_channels=((1), (1)),
        voxel_size=p["voxel"], block_resolution=8, block_count=60000, device=o3c.Device("CPU:0"))
    intrinsic = o3c.Tensor(K, o3c.float64)
    for k, T in zip(frames, cams, strict=True):
        depth = np.asarray(o3d.io.read_image(str(Path(folder) / "rgbd-frames" / f"frame-{k:06d}.depth.png")))
        image = o3d.t.geometry.Image(o3c.Tensor(depth.astype(np.float32) / 1000.0))
        extrinsic = o3c.Tensor(np.linalg.inv(T), o3c.float64)
        blocks = grid.compute_unique_block_coordinates(image, intrinsic, extrinsic, 1.0, 6.0, p["truncation"] / p["voxel"])
        grid.integrate(blocks, image, intrinsic, extrinsic, 1.0, 6.0, p["truncation"] / p["voxel"])
    pts = grid.extract_point_cloud(weight_threshold=p["min_weight"]).point.positions.numpy().astype(np.float64)
    lo, hi = np.array(p["crop"][0::2]), np.array(p["crop"][1::2])
    pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
    return grid_subsample(pts, voxel), first_pose


def real_kinect_frames(folder: Path = REAL_DIR, voxel: float = 0.025) -> list[np.ndarray]:
    """The prepared single frames (npy/frame-*.npy), each voxelised at 2.5 cm."""
    return [grid_subsample(np.load(p).astype(np.float64), voxel) for p in sorted((Path(folder) / "npy").glob("*.npy"))]

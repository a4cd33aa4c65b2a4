"""RRE / RTE of `amr batch` on the 50 Kinect depth frames of ../shared, against their poses.

    .venv/bin/amr batch ../shared/data/real/7scenes_redkitchen_kinect_frames/rgbd-frames \
        --intrinsics ../shared/data/real/7scenes_redkitchen_kinect_frames/camera-intrinsics.txt \
        --depth-scale 1000 --workers 1 --out build/kinect/results.jsonl
    .venv/bin/python bench/kinect_depth_batch.py build/kinect/results.jsonl [--frames DIR] [--rows]

The batch reads the 16-bit depth PNGs (frame-XXXXXX.depth.png, millimetres) as camera-frame
clouds in metres and registers the 49 consecutive pairs. Each pose file frame-XXXXXX.pose.txt is
camera-to-world, so the true transform of a pair a -> b (source a into target b's frame) is
T_target_source = inv(P_b) @ P_a, with the matrix inverse: the stored rotations are not quite
orthonormal (singular values 0.99994 to 0.99996), and a rigid inverse (R^T) would leave a scale
error that the trace-based RRE reads as about 1 degree on every pair. The product's rotation is
then projected onto SO(3) (its singular values are within 2e-7 of 1). Prints the error statistics (degrees, metres), the share of
pairs under the 3DMatch-style thresholds (RRE < 15 deg, RTE < 0.3 m) and a tighter pair
(RRE < 2 deg, RTE < 0.05 m); the same errors for the identity (what "no motion" scores: the
frames are 1/30 s apart, so this is the bar to clear); the error of the trajectory's last pose
(first -> last frame through the 49 chained pairs) against inv(P_first) @ P_last; with --icp,
open3d point-to-plane ICP from the identity as a classical reference; with --rows, every pair.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from amr.geometry import relative_rotation_error, relative_translation_error

REPO_ROOT = Path(__file__).resolve().parents[1]
FRAMES = REPO_ROOT.parent / "shared" / "data" / "real" / "7scenes_redkitchen_kinect_frames" / "rgbd-frames"
# (name, max RRE in degrees, max RTE in metres)
THRESHOLDS = (("rre15_rte0.3", 15.0, 0.3), ("rre2_rte0.05", 2.0, 0.05))


def pose_of(frames: Path, depth_name: str) -> np.ndarray:
    """The (4, 4) camera-to-world pose beside a depth image: frame-000008.depth.png -> frame-000008.pose.txt."""
    stem = depth_name.split(".")[0]
    return np.loadtxt(frames / f"{stem}.pose.txt", dtype=np.float64).reshape(4, 4)


def true_transform(frames: Path, source: str, target: str) -> np.ndarray:
    """(4, 4) T_target_source = inv(P_target) @ P_source, rotation projected onto SO(3)."""
    truth = np.linalg.inv(pose_of(frames, target)) @ pose_of(frames, source)
    u, _, vt = np.linalg.svd(truth[:3, :3])
    truth[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    return truth


def pair_errors(results: Path, frames: Path) -> list[dict]:
    """One row per results line: the pair, its RRE (deg) and RTE (m) against the poses, or its error."""
    rows = []
    for line in results.read_text().splitlines():
        if not line.strip():
            continue
        record = json.loads(line)
        row = {"id": record["id"]}
        if "error" in record:
            row["error"] = record["error"]["message"]
            rows.append(row)
            continue
        truth = true_transform(frames, record["source"], record["target"])
        estimate = np.asarray(record["transform"], dtype=np.float64)
        row.update(rre_deg=relative_rotation_error(estimate, truth), rte_m=relative_translation_error(estimate, truth),
                   true_rotation_deg=relative_rotation_error(np.eye(4), truth),
                   true_translation_m=float(np.linalg.norm(truth[:3, 3])),
                   registered=record.get("registered"), total_s=record.get("timings", {}).get("total_s"))
        rows.append(row)
    return sorted(rows, key=lambda row: row["id"])


def icp_reference(frames: Path, camera, source: str, target: str) -> np.ndarray:
    """(4, 4) open3d point-to-plane ICP of the pair from the identity (1 cm voxels, 5 cm gate)."""
    import open3d as o3d

    from amr.io import read_point_cloud

    def prepared(name: str):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(read_point_cloud(frames / name, camera=camera)))
        cloud = cloud.voxel_down_sample(0.01)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
        return cloud

    result = o3d.pipelines.registration.registration_icp(
        prepared(source), prepared(target), 0.05, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPlane())
    return np.asarray(result.transformation)


def chain_error(trajectory: Path, frames: Path, names: list[str]) -> dict:
    """RRE / RTE of the KITTI trajectory's last pose (last frame into the first's frame) against
    inv(P_first) @ P_last."""
    poses = np.loadtxt(trajectory, dtype=np.float64).reshape(-1, 3, 4)
    last = np.eye(4)
    last[:3] = poses[-1]
    truth = true_transform(frames, names[len(poses) - 1], names[0])
    return {"frames": len(poses), "rre_deg": relative_rotation_error(last, truth),
            "rte_m": relative_translation_error(last, truth),
            "true_rotation_deg": relative_rotation_error(np.eye(4), truth),
            "true_translation_m": float(np.linalg.norm(truth[:3, 3]))}


def summary_of(rows: list[dict]) -> dict:
    ok = [row for row in rows if "error" not in row]
    rre = np.array([row["rre_deg"] for row in ok])
    rte = np.array([row["rte_m"] for row in ok])
    summary = {"pairs": len(rows), "errors": len(rows) - len(ok)}
    if ok:
        summary.update(
            rre_deg={"mean": float(rre.mean()), "median": float(np.median(rre)), "max": float(rre.max())},
            rte_m={"mean": float(rte.mean()), "median": float(np.median(rte)), "max": float(rte.max())},
            registered_flag=int(sum(bool(row["registered"]) for row in ok)),
            identity={"rre_deg_mean": float(np.mean([row["true_rotation_deg"] for row in ok])),
                      "rre_deg_median": float(np.median([row["true_rotation_deg"] for row in ok])),
                      "rte_m_mean": float(np.mean([row["true_translation_m"] for row in ok])),
                      "rte_m_median": float(np.median([row["true_translation_m"] for row in ok]))})
        if all("icp_rre_deg" in row for row in ok):
            summary["icp"] = {"rre_deg_mean": float(np.mean([row["icp_rre_deg"] for row in ok])),
                              "rre_deg_median": float(np.median([row["icp_rre_deg"] for row in ok])),
                              "rte_m_mean": float(np.mean([row["icp_rte_m"] for row in ok])),
                              "rte_m_median": float(np.median([row["icp_rte_m"] for row in ok]))}
        for name, max_rre, max_rte in THRESHOLDS:
            summary[f"recall_{name}"] = float(np.mean((rre < max_rre) & (rte < max_rte))) * len(ok) / len(rows)
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", type=Path, help="the results JSONL of `amr batch` on the frames")
    parser.add_argument("--frames", type=Path, default=FRAMES, help=f"the frames folder (default {FRAMES})")
    parser.add_argument("--rows", action="store_true", help="also print every pair")
    parser.add_argument("--icp", action="store_true", help="also run point-to-plane ICP from the identity")
    parser.add_argument("--intrinsics", type=Path, default=FRAMES.parent / "camera-intrinsics.txt",
                        help="the camera matrix file, for --icp")
    args = parser.parse_args(argv)
    if not args.frames.is_dir():
        print(f"no frames at {args.frames}", file=sys.stderr)
        return 2
    rows = pair_errors(args.results, args.frames)
    if args.icp:
        from amr.io import camera_from_argument

        camera = camera_from_argument(str(args.intrinsics), "7scenes")
        for row in rows:
            if "error" not in row:
                source, target = row["id"].split("->")
                truth = true_transform(args.frames, source, target)
                estimate = icp_reference(args.frames, camera, source, target)
                row.update(icp_rre_deg=relative_rotation_error(estimate, truth),
                           icp_rte_m=relative_translation_error(estimate, truth))
    if args.rows:
        for row in rows:
            print(json.dumps(row))
    summary = summary_of(rows)
    trajectory = args.results.parent / (args.results.stem + ".kitti.txt")
    if trajectory.is_file():
        names = sorted(path.name for path in args.frames.glob("*.depth.png"))
        summary["chain_first_to_last"] = chain_error(trajectory, args.frames, names)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

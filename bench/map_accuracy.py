"""ATE and RPE of an `amr batch --map` folder against ground-truth poses, for its optimised and its
chained poses (both in poses.json):

    python bench/map_accuracy.py MAPDIR --gt-poses DIR|truth.json

--gt-poses: a folder with one 4x4 camera-to-world text file per scan (7-Scenes' frame-*.pose.txt;
the scan's name with `.depth.png` replaced by `.pose.txt`), a poses.json of the same shape
as the map's ("poses": {scan: 4x4}), or a KITTI odometry sequence folder (ROOT/sequences/NN, its
poses in ROOT/poses/NN.txt; scans named by frame number, NNNNNN.bin). Rotations of the ground truth are projected onto SO(3)
(7-Scenes' stored poses are not exactly orthonormal). Both trajectories are compared in the first
scan's frame, without a further alignment (the map's world is the first scan): ATE is the RMSE
of the scan positions; RPE the mean rotation and translation error of consecutive relative poses.
Scans a trajectory leaves unplaced are counted, and left out of its figures; so are scans the truth
has no pose for (a foreign scan), which should stay unplaced ("foreign_placed" counts those placed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from amr.geometry import invert, relative_rotation_error  # noqa: E402


def _rigid(matrix: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(matrix[:3, :3])
    rigid = np.array(matrix, dtype=np.float64)
    rigid[:3, :3] = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    rigid[3] = [0, 0, 0, 1]
    return rigid


def ground_truth(names: list[str], source: Path) -> list[np.ndarray | None]:
    """Per scan its true world_from_scan, or None for a scan with no truth (a foreign scan)."""
    if (source / "calib.txt").is_file() and (source.parent.parent / "poses" / f"{source.name}.txt").is_file():
        # a KITTI odometry sequence folder (ROOT/sequences/NN): velodyne poses from camera 0's and Tr
        from amr.io.pairsets import read_kitti_calibration, read_kitti_poses

        camera = read_kitti_poses(source.parent.parent / "poses" / f"{source.name}.txt")
        velodyne_to_camera = read_kitti_calibration(source / "calib.txt")
        return [camera[int(Path(name).stem)] @ velodyne_to_camera for name in names]
    if source.is_file():
        poses = json.loads(source.read_text())["poses"]
        return [None if poses[name] is None else _rigid(np.array(poses[name])) for name in names]
    return [_rigid(np.loadtxt(source / name.replace(".depth.png", ".pose.txt"))) for name in names]


def accuracy(poses: list[np.ndarray | None], truth: list[np.ndarray | None]) -> dict:
    """Figures of one trajectory (world = its first scan) against the truth (any world); scans
    without a truth are left out, and counted when the trajectory placed them anyway."""
    reference = invert(truth[0])
    foreign_placed = sum(t is None and p is not None for p, t in zip(poses, truth, strict=True))
    keep = [i for i, t in enumerate(truth) if t is not None]
    poses, truth = [poses[i] for i in keep], [reference @ truth[i] for i in keep]
    placed = [i for i, pose in enumerate(poses) if pose is not None]
    offsets = [np.linalg.norm(poses[i][:3, 3] - truth[i][:3, 3]) for i in placed]
    rpe_r, rpe_t = [], []
    for i in range(len(poses) - 1):
        if poses[i] is None or poses[i + 1] is None:
            continue
        estimate, true = invert(poses[i]) @ poses[i + 1], invert(truth[i]) @ truth[i + 1]
        rpe_r.append(relative_rotation_error(estimate, true))
        rpe_t.append(float(np.linalg.norm(estimate[:3, 3] - true[:3, 3])))
    return {"placed": len(placed), "scans": len(poses), "foreign_placed": foreign_placed,
            "ate_rmse": float(np.sqrt(np.mean(np.square(offsets)))) if offsets else None,
            "ate_max": float(np.max(offsets)) if offsets else None,
            "rpe_rot_deg": float(np.mean(rpe_r)) if rpe_r else None,
            "rpe_trans": float(np.mean(rpe_t)) if rpe_t else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("map", type=Path)
    parser.add_argument("--gt-poses", type=Path, required=True)
    args = parser.parse_args()
    poses = json.loads((args.map / "poses.json").read_text())
    names = list(poses["poses"])
    truth = ground_truth(names, args.gt_poses)
    summary = json.loads((args.map / "summary.json").read_text())
    report = {"map": str(args.map), "edges": summary["edges"], "kept": summary["kept"], "pruned": summary["pruned"],
              "untrusted": summary["untrusted"], "unconnected": summary["unconnected"]}
    for key in ("chained_poses", "poses"):
        trajectory = [None if poses[key][n] is None else np.array(poses[key][n]) for n in names]
        report["optimised" if key == "poses" else "chained"] = accuracy(trajectory, truth)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()

"""Writing LiDAR sequences in the KITTI odometry layout, as `amr.io.pairsets.load_kitti` reads them.

    OUT/sequences/NN/velodyne/000000.bin   float32 records x, y, z, reflectance (velodyne frame: x forward, y left, z up)
    OUT/sequences/NN/calib.txt             P0..P3 (nominal, no images are rendered) and Tr (velodyne -> camera 0)
    OUT/sequences/NN/times.txt             seconds per frame (10 Hz)
    OUT/poses/NN.txt                       per frame 12 numbers: the row-major 3x4 camera-0-to-world pose

The convention is KITTI's: the poses are those of the left grey camera
(camera 0: x right, y down, z forward), in the frame of camera 0 at the first
frame of the sequence (the first line is the identity); velodyne points map
into camera 0 by Tr. The sensor's scene pose W_velo (velodyne-to-scene)
therefore gives W_cam = W_velo inv(Tr) and P_i = inv(W_cam_0) W_cam_i, and a
reader recovers velodyne-to-velodyne ground truth as
inv(Tr) inv(P_j) P_i Tr = inv(W_velo_j) W_velo_i, which is what
`load_kitti` computes.

TR is an exact rotation (velodyne x forward -> camera z, y left -> -x,
z up -> -y) with the translation of KITTI's sequences 00-02 calibration.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from amr.geometry import invert

# velodyne -> camera 0, p_cam = TR @ p_velo
TR = np.array([
    [0.0, -1.0, 0.0, -0.012],
    [0.0, 0.0, -1.0, -0.054],
    [1.0, 0.0, 0.0, -0.292],
    [0.0, 0.0, 0.0, 1.0],
])
# KITTI 00-02 rectified projections (focal 718.856 px, stereo baseline 0.537 m): nominal, no images here
_P0 = np.array([[718.856, 0.0, 607.1928, 0.0], [0.0, 718.856, 185.2157, 0.0], [0.0, 0.0, 1.0, 0.0]])
_P1 = _P0 + np.array([[0.0, 0.0, 0.0, -386.1448], [0.0] * 4, [0.0] * 4])
FRAME_SECONDS = 0.1


def sequence_name(index: int) -> str:
    """KITTI's two-digit sequence folder name ('00', '01', ...)."""
    return f"{index:02d}"


def camera_poses(sensor_poses: np.ndarray, tr: np.ndarray = TR) -> np.ndarray:
    """KITTI poses (F, 4, 4): camera 0 of each frame in camera 0 of frame 0, from velodyne-to-scene poses."""
    cams = np.asarray(sensor_poses, dtype=np.float64) @ invert(tr)
    poses = invert(cams[0]) @ cams
    poses[0] = np.eye(4)  # exactly, as KITTI's first line
    return poses


def _row(matrix: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(matrix)[:3, :4].ravel())


def format_poses(poses: np.ndarray) -> str:
    """poses (F, 4, 4) as a poses file: one line of 12 numbers each (row-major 3x4)."""
    return "".join(_row(p) + "\n" for p in poses)


def poses_as_written(poses: np.ndarray) -> np.ndarray:
    """poses (F, 4, 4) rounded as `write_poses` writes them (what a reader gets back)."""
    out = np.tile(np.eye(4), (len(poses), 1, 1))
    out[:, :3, :] = np.array(format_poses(poses).split(), dtype=np.float64).reshape(-1, 3, 4)
    return out


def write_poses(path: Path, poses: np.ndarray) -> Path:
    """poses (F, 4, 4) -> poses file (format_poses)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(format_poses(poses), encoding="ascii")
    return path


def write_calibration(path: Path, tr: np.ndarray = TR) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"P0: {_row(_P0)}", f"P1: {_row(_P1)}", f"P2: {_row(_P0)}", f"P3: {_row(_P1)}", f"Tr: {_row(tr)}"]
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    return path


def write_sweep(path: Path, records: np.ndarray) -> Path:
    """(N, 4) x, y, z, reflectance as little-endian float32 records (a velodyne .bin)."""
    records = np.asarray(records)
    if records.ndim != 2 or records.shape[1] != 4:
        raise ValueError(f"expected (N, 4) records, got {records.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(np.ascontiguousarray(records, dtype="<f4").tobytes())
    return path


def sequence_paths(root: str | Path, seq: str) -> dict[str, Path]:
    root = Path(root)
    folder = root / "sequences" / seq
    return {"velodyne": folder / "velodyne", "calib": folder / "calib.txt", "times": folder / "times.txt",
            "poses": root / "poses" / f"{seq}.txt"}


def write_sequence_index(root: str | Path, seq: str, sensor_poses: np.ndarray, tr: np.ndarray = TR) -> np.ndarray:
    """Writes poses/NN.txt, calib.txt and times.txt of a sequence; returns its KITTI poses (F, 4, 4)."""
    paths = sequence_paths(root, seq)
    poses = camera_poses(sensor_poses, tr)
    write_poses(paths["poses"], poses)
    write_calibration(paths["calib"], tr)
    paths["times"].write_text("".join(f"{k * FRAME_SECONDS:.6e}\n" for k in range(len(poses))), encoding="ascii")
    return poses


def sweep_path(root: str | Path, seq: str, frame: int) -> Path:
    return sequence_paths(root, seq)["velodyne"] / f"{frame:06d}.bin"

"""A real low-overlap pair set from the Kinect depth frames of ../shared (validation and reports
only, never training): frame pairs of the kitchen sweep, each cloud cropped by a plane so that
their overlap under the ground truth falls in 10-30%, the way the sealed benchmark cuts real
fragments. Evaluate it with `--random-rotation 180`, as the sources come in nearly aligned.

    python bench/make_kinect_lowoverlap.py --out data/real/kinect_lo [--pairs 24]

Deterministic (seeded). Each cloud is one depth frame back-projected (x = (u - cx) z / fx, ...),
in its camera frame, grid-subsampled at 1 cm; the ground truth is inv(P_b) @ P_a.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from amr.geometry import apply, grid_subsample, invert, overlap_ratio  # noqa: E402
from amr.io.pairsets import save_cloud_npy, write_pair_set  # noqa: E402

KINECT = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "7scenes_redkitchen_kinect_frames"
OVERLAP_RADIUS = 0.0375  # 1.5 voxels of 2.5 cm, as the benchmarks measure it


def frame_cloud(index: int) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) in the camera frame, metres, at 1 cm; camera-to-world pose (4, 4))."""
    import open3d as o3d

    frames = KINECT / "rgbd-frames"
    depth = np.asarray(o3d.io.read_image(str(frames / f"frame-{index:06d}.depth.png"))).astype(np.float64) / 1000.0
    intrinsics = np.loadtxt(KINECT / "camera-intrinsics.txt")
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    points = np.c_[(u - intrinsics[0, 2]) * z / intrinsics[0, 0], (v - intrinsics[1, 2]) * z / intrinsics[1, 1], z]
    return grid_subsample(points, 0.01), np.loadtxt(frames / f"frame-{index:06d}.pose.txt")


def crop_to_overlap(src: np.ndarray, tgt: np.ndarray, truth: np.ndarray, wanted: float,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Keeps the source on one side of a plane and the target on the other, sliding the plane until
    the overlap (share of source points within OVERLAP_RADIUS of the target under truth) is about
    `wanted`; None when no cut reaches it."""
    direction = rng.normal(size=3)
    direction[1] *= 0.3  # mostly sideways or in depth: a cut across the floor would leave slivers
    direction /= np.linalg.norm(direction)
    src_in_tgt = apply(truth, src)
    best = None
    for margin in np.linspace(-1.0, 1.0, 81):
        centre = np.median(tgt @ direction)
        keep_src = src_in_tgt @ direction < centre + margin
        keep_tgt = tgt @ direction > centre - margin
        if keep_src.sum() < 3000 or keep_tgt.sum() < 3000:
            continue
        overlap = overlap_ratio(grid_subsample(src[keep_src], 0.025), grid_subsample(tgt[keep_tgt], 0.025),
                                truth, OVERLAP_RADIUS)
        if best is None or abs(overlap - wanted) < abs(best[2] - wanted):
            best = (src[keep_src], tgt[keep_tgt], overlap)
    if best is None or not 0.1 <= best[2] <= 0.3:
        return None
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--pairs", type=int, default=24)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    indices = list(range(8, 58))
    clouds = {}
    entries = []
    attempts = 0
    while len(entries) < args.pairs and attempts < 10 * args.pairs:
        attempts += 1
        a, b = sorted(rng.choice(indices, 2, replace=False))
        if b - a < 4:
            continue
        for k in (a, b):
            if k not in clouds:
                clouds[k] = frame_cloud(int(k))
        (src, pose_a), (tgt, pose_b) = clouds[a], clouds[b]
        truth = invert(pose_b) @ pose_a
        cropped = crop_to_overlap(src, tgt, truth, rng.uniform(0.1, 0.3), rng)
        if cropped is None:
            continue
        pair_id = f"frame{a}_to_frame{b}_{len(entries):02d}"
        entries.append({"id": pair_id, "source": save_cloud_npy(args.out, f"{pair_id}_src.npy", cropped[0]),
                        "target": save_cloud_npy(args.out, f"{pair_id}_tgt.npy", cropped[1]),
                        "T_target_source": truth, "overlap": cropped[2]})
        print(f"{pair_id}: overlap {cropped[2]:.2f}, {len(cropped[0])} + {len(cropped[1])} points", flush=True)
    write_pair_set(args.out, entries, "kinect_lowoverlap")
    print(f"{len(entries)} pairs -> {args.out}")


if __name__ == "__main__":
    main()

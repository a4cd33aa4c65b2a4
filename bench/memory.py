"""Peak memory (RSS) of one registration through the shipped runtime, one fresh process per case.

    OMP_NUM_THREADS=1 .venv/bin/python bench/memory.py [--bundle models/indoor] [--cases ...]

Cases (two synthetic room scans each, the target cropped to about 60% overlap and moved):
- pair-100k: two 100k-point clouds of a 4 x 3 m room corner at the 2.5 cm reference voxel (a
  dense indoor scan; voxelisation brings it to the model's 5 cm input);
- largest: two clouds at the bundle's raw-point limit (`limits.max_points`), of a room scaled
  so each has just under `limits.max_superpoints` superpoints: the largest input the default
  limits admit, and the worst case of the pairwise structure embedding;
- over-limit: the same room 1.3x larger, which the runtime must refuse with a clear error
  before it builds anything of size superpoints^2.

Each case runs in its own process (so one case's peak does not hide another's) and prints the
process's peak RSS (VmHWM) after loading the bundle and after registering, the superpoint
counts and the time; the target is a peak under 2 GB.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

CASES = ("pair-100k", "largest", "over-limit")


def peak_rss_mib() -> float:
    """This process's peak resident set size (VmHWM) in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def room_scan(num_points: int, size: tuple[float, float, float], seed: int) -> np.ndarray:
    """(num_points, 3) metres: floor, two walls and furniture-like boxes of a room corner of `size`,
    sampled uniformly by area (what a scan from inside the room sees)."""
    rng = np.random.default_rng(seed)
    width, depth, height = size
    # (origin, edge u, edge v) of each rectangle
    faces = [((0, 0, 0), (width, 0, 0), (0, depth, 0)), ((0, 0, 0), (width, 0, 0), (0, 0, height)),
             ((0, 0, 0), (0, depth, 0), (0, 0, height))]
    for _ in range(6):
        x, y = rng.uniform(0.3, width - 1.0), rng.uniform(0.3, depth - 1.0)
        w, d, h = rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.9), rng.uniform(0.4, 1.2)
        faces += [((x, y, h), (w, 0, 0), (0, d, 0)), ((x, y, 0), (w, 0, 0), (0, 0, h)),
                  ((x, y, 0), (0, d, 0), (0, 0, h)), ((x + w, y, 0), (0, d, 0), (0, 0, h)),
                  ((x, y + d, 0), (w, 0, 0), (0, 0, h))]
    origins, edges_u, edges_v = (np.array(a, dtype=np.float64) for a in zip(*faces, strict=True))
    areas = np.linalg.norm(np.cross(edges_u, edges_v), axis=1)
    face = rng.choice(len(faces), num_points, p=areas / areas.sum())
    u, v = rng.random((2, num_points, 1))
    return origins[face] + u * edges_u[face] + v * edges_v[face] + rng.normal(0, 0.002, (num_points, 3))


def scan_pair(num_points: int, size: tuple[float, float, float], seed: int = 0):
    """Source and target (each (num_points, 3) metres) of one room, overlapping on the middle 60% of
    its width, the target moved by a known rigid transform; returns (src, tgt, transform)."""
    from scipy.spatial.transform import Rotation

    from amr.geometry import make_transform

    room = room_scan(int(num_points / 0.6), size, seed)
    x = room[:, 0] / size[0]
    src, tgt = room[x < 0.8][:num_points], room[x > 0.2][:num_points]
    rotation = Rotation.from_euler("zyx", [40, 5, -3], degrees=True).as_matrix()
    transform = make_transform(rotation, np.array([0.5, -0.3, 0.1]))
    return src, tgt @ transform[:3, :3].T + transform[:3, 3], transform


def superpoints_of(points: np.ndarray, manifest) -> int:
    from amr.geometry import prepare_cloud

    return len(prepare_cloud(points - points.mean(axis=0), manifest.preprocess).points_c)


def room_at_superpoints(manifest, num_points: int, target: int) -> tuple[float, float, float]:
    """A room size whose two scans have at most `target` superpoints each (bisection on its scale)."""
    base = np.array([5.0, 4.0, 2.6])
    low, high = 0.5, 4.0
    for _ in range(10):
        scale = 0.5 * (low + high)
        src, tgt, _ = scan_pair(num_points, tuple(base * scale))
        count = max(superpoints_of(src, manifest), superpoints_of(tgt, manifest))
        low, high = (scale, high) if count <= target else (low, scale)
    return tuple(base * low)


def run_case(case: str, bundle: Path, threads: int) -> dict:
    from amr.io.errors import InvalidPointCloudError
    from amr.runtime.runtime import Runtime

    runtime = Runtime.load(bundle, threads=threads)
    limits = runtime.manifest.limits
    loaded_mib = peak_rss_mib()
    if case == "pair-100k":
        num_points, size = 100_000, (4.0, 3.0, 2.5)
    else:
        num_points = limits.max_points
        size = room_at_superpoints(runtime.manifest, num_points, int(limits.max_superpoints * 0.98))
        if case == "over-limit":
            size = tuple(1.3 * s for s in size)
    src, tgt, truth = scan_pair(num_points, size)
    row = {"case": case, "points": [len(src), len(tgt)], "room_m": [round(s, 2) for s in size],
           "superpoints": [superpoints_of(src, runtime.manifest), superpoints_of(tgt, runtime.manifest)],
           "loaded_peak_mib": round(loaded_mib, 1)}
    start = time.perf_counter()
    try:
        result = runtime.register(src, tgt)
        from amr.geometry import relative_rotation_error

        row |= {"ok": True, "rre_deg": round(float(relative_rotation_error(result.transform, truth)), 3),
                "steps": len(result.chain.steps) - 1}
    except InvalidPointCloudError as exc:
        row |= {"ok": False, "error": str(exc)}
    row |= {"seconds": round(time.perf_counter() - start, 2), "peak_mib": round(peak_rss_mib(), 1)}
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("models/indoor"))
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(run_case(args.child, args.bundle, args.threads)))
        return
    print(f"{'case':<12} {'points':>17} {'superpoints':>12} {'loaded MiB':>11} {'peak MiB':>9} {'s':>7}  outcome")
    for case in args.cases.split(","):
        if case not in CASES:
            raise SystemExit(f"unknown case {case!r}; cases: {', '.join(CASES)}")
        out = subprocess.run([sys.executable, __file__, "--child", case, "--bundle", str(args.bundle),
                              "--threads", str(args.threads)], capture_output=True, text=True)
        if out.returncode != 0:
            print(f"{case:<12} failed (exit {out.returncode}): {out.stderr.strip()[-500:]}")
            continue
        row = json.loads(out.stdout.strip().splitlines()[-1])
        outcome = f"registered, RRE {row['rre_deg']} deg" if row["ok"] else f"refused: {row['error']}"
        print(f"{case:<12} {row['points'][0]:>8}+{row['points'][1]:<8} {row['superpoints'][0]:>5}+"
              f"{row['superpoints'][1]:<6} {row['loaded_peak_mib']:>11} {row['peak_mib']:>9} {row['seconds']:>7}"
              f"  {outcome}")


if __name__ == "__main__":
    main()

"""A KITTI-layout folder of farther pairs from an existing one (for validation negatives).

Usage: python bench/kitti_far_pairs.py SRC OUT [--distances 20 30 40]

OUT links SRC's sequences and poses and gets a pairs.txt (which `load_kitti` uses instead of its
10 m rule) of frame pairs whose sensors are at least each of the distances apart, cycling
through them along each sequence. Farther pairs overlap less, so a model that registers every
10 m pair also fails some of these: the wrong candidates a verification fit needs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from amr.io.pairsets import kitti_distance_pairs


def far_pairs(poses: np.ndarray, distances: list[float]) -> list[tuple[int, int]]:
    """(i, j) frame pairs: from frame i, the first j at least distances[n] away (n cycling), then
    on from j + 1. poses: (F, 4, 4) camera-to-world, metres."""
    centres = poses[:, :3, 3]
    pairs, i, n = [], 0, 0
    while i < len(centres) - 1:
        gaps = np.linalg.norm(centres[i + 1:] - centres[i], axis=1)
        far = np.flatnonzero(gaps >= distances[n % len(distances)])
        if far.size == 0:
            break
        j = i + 1 + int(far[0])
        pairs.append((i, j))
        i, n = j + 1, n + 1
    return pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--distances", type=float, nargs="+", default=[20.0, 30.0, 40.0])
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=False)
    for name in ("sequences", "poses"):
        (args.out / name).symlink_to((args.src / name).resolve())
    lines = [f"# frame pairs at least {args.distances} m apart, from {args.src}"]
    for pose_file in sorted((args.src / "poses").glob("*.txt")):
        rows = np.loadtxt(pose_file).reshape(-1, 3, 4)
        poses = np.tile(np.eye(4), (len(rows), 1, 1))
        poses[:, :3, :] = rows
        assert kitti_distance_pairs(poses)  # the sequence is long enough for KITTI's own rule
        lines += [f"{pose_file.stem} {i} {j}" for i, j in far_pairs(poses, args.distances)]
    (args.out / "pairs.txt").write_text("\n".join(lines) + "\n")
    print(f"{len(lines) - 1} pairs -> {args.out}")


if __name__ == "__main__":
    main()

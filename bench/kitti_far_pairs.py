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

from amr.io.pairsets import kitti_distance_pairs, read_kitti_poses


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
        pairs = kitti_distance_pairs(read_kitti_poses(pose_file), args.distances)
        lines += [f"{pose_file.stem} {i} {j}" for i, j in pairs]
    (args.out / "pairs.txt").write_text("\n".join(lines) + "\n")
    print(f"{len(lines) - 1} pairs -> {args.out}")


if __name__ == "__main__":
    main()

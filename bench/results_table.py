"""Formats `amr eval --out` JSON files as one markdown table (for docs/RESULTS.md).

    python bench/results_table.py runs/real/bunny_*.json runs/real/kinect_*.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

FAMILIES = ("3dmatch_rmse", "rre15_rte0.3", "kitti_rre5_rte2")


def fmt(value, spec: str = ".3g") -> str:
    return "-" if value is None else format(value, spec)


def row(path: Path) -> str:
    report = json.loads(path.read_text())
    summary = report["summary"]
    families = {f["name"]: f for f in summary["families"]}
    primary = families[summary["primary"]]
    path_parts = Path(report["pairs"]).parts
    pairs = "/".join(path_parts[-2:]) if path_parts[-1] in ("test", "val", "train") else path_parts[-1]
    if report["options"].get("random_rotation_deg"):
        pairs += f" (source rotated <= {report['options']['random_rotation_deg']:g} deg)"
    recalls = " | ".join(fmt(100 * families[name]["recall"], ".1f") for name in FAMILIES)
    return (f"| {pairs} ({summary['num_pairs']}) | {report['method']} | {recalls} | "
            f"{fmt(primary['rre_median_deg'])} | {fmt(primary['rte_median'])} | "
            f"{fmt(summary['time_median_s'], '.2f')} | {fmt(summary['time_p90_s'], '.2f')} |")


def main(paths: list[str]) -> None:
    print("| pairs | method | RR 3DMatch RMSE | RR RRE<15 & RTE<0.3 | RR KITTI | RRE med (deg) "
          "| RTE med | time med (s) | time p90 (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for path in paths:
        print(row(Path(path)))


if __name__ == "__main__":
    main(sys.argv[1:])

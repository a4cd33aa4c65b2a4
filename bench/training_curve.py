"""Prints a training run's curve (losses and validation RR against iterations and hours) as markdown.

    python bench/training_curve.py export/checkpoints/base/log.jsonl [--every 100]
"""

from __future__ import annotations

import argparse
import json


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("log")
    parser.add_argument("--every", type=int, default=100, help="loss rows every N iterations")
    args = parser.parse_args()
    records = [json.loads(line) for line in open(args.log) if line.strip()]
    print("| iteration | hours | loss_c | loss_f | val RR | val RRE med (deg) | val RTE med | val inlier ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for record in records:
        if "val_rr" in record:
            print(f"| {record['iteration']} | {record['hours']:.2f} | | | {100 * record['val_rr']:.1f}% "
                  f"({record['val_pairs']} pairs) | {record['val_rre_med']:.3g} | {record['val_rte_med']:.3g} | "
                  f"{record['val_inlier_ratio']:.3f} |")
        elif record["iteration"] % args.every == 0:
            print(f"| {record['iteration']} | {record['hours']:.2f} | {record['loss_c']:.3f} | "
                  f"{record['loss_f']:.3f} | | | | |")


if __name__ == "__main__":
    main()

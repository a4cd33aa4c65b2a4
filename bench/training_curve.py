"""Prints a training run's curve (losses, validation RR, PIR and IR against iterations and hours) as markdown.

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
    print("| iteration | hours | loss_c | loss_f | val RR | val RRE med (deg) | val RTE med | val PIR | val IR | note |")
    print("|---|---|---|---|---|---|---|---|---|---|")

    def cell(record, key, fmt):
        return format(record[key], fmt) if key in record else ""

    for record in records:
        if "event" in record:
            changes = ", ".join(f"{k}={v}" for k, v in record.items() if k not in ("iteration", "hours", "event"))
            print(f"| {record['iteration']} | {record['hours']:.2f} | | | | | | | | {record['event']}: {changes} |")
        elif "val_rr" in record:
            print(f"| {record['iteration']} | {record['hours']:.2f} | | | {100 * record['val_rr']:.1f}% "
                  f"({record['val_pairs']} pairs) | {record['val_rre_med']:.3g} | {record['val_rte_med']:.3g} | "
                  f"{cell(record, 'val_pir', '.3f')} | {cell(record, 'val_ir', '.3f')} | |")
        elif record["iteration"] % args.every == 0:
            print(f"| {record['iteration']} | {record['hours']:.2f} | {record['loss_c']:.3f} | "
                  f"{record['loss_f']:.3f} | | | | | | |")


if __name__ == "__main__":
    main()

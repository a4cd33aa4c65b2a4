"""Two `amr eval --out` runs of the same pairs, compared pair by pair: the same successes, and how far
apart their final transforms are (e.g. amr-onnx-K through the bundle against the torch amr-K).

    .venv/bin/python bench/compare_runs.py runs/eval/s4/amr-5_lomatch.json runs/eval/s4/amr-onnx-5_lomatch.json

Prints each run's RR (its primary family), the pairs that succeed in one run only with the exact
two-sided sign test on them (McNemar's test: the chance of a split at least this uneven if both
runs were equally good), and the rotation (deg) and translation differences between the two
estimates of each pair: max, median, and the share below 1e-3 deg and 1e-5 (the pair set's
units) together.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.stats import binomtest

from amr.geometry import relative_rotation_error, relative_translation_error


def sign_test_p(first_only: int, second_only: int) -> float:
    """Two-sided exact sign test on the discordant pairs (1.0 when there are none)."""
    total = first_only + second_only
    return 1.0 if total == 0 else float(binomtest(first_only, total, 0.5).pvalue)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("first", type=Path)
    parser.add_argument("second", type=Path)
    args = parser.parse_args()
    runs = [json.loads(path.read_text()) for path in (args.first, args.second)]
    rows = [{row["id"]: row for row in run["rows"]} for run in runs]
    if set(rows[0]) != set(rows[1]):
        raise SystemExit("the two runs evaluated different pairs")
    primary = runs[0]["summary"]["primary"]
    ids = sorted(rows[0])
    success = [np.array([bool(r[i]["success"].get(primary)) for i in ids]) for r in rows]
    for path, run, ok in zip((args.first, args.second), runs, success, strict=True):
        print(f"{path}: {run['method']}, RR {100 * ok.mean():.1f}% ({primary}, {len(ids)} pairs)")
    first_only, second_only = int((success[0] & ~success[1]).sum()), int((~success[0] & success[1]).sum())
    print(f"succeed in the first only: {first_only}, in the second only: {second_only} "
          f"(sign test p = {sign_test_p(first_only, second_only):.2f})")
    both = [i for i in ids if rows[0][i]["transform"] is not None and rows[1][i]["transform"] is not None]
    rre = np.array([relative_rotation_error(np.array(rows[0][i]["transform"]), np.array(rows[1][i]["transform"]))
                    for i in both])
    rte = np.array([relative_translation_error(np.array(rows[0][i]["transform"]), np.array(rows[1][i]["transform"]))
                    for i in both])
    if not len(both):
        print("no pair has a transform in both runs")
        return
    print(f"transform differences over {len(both)} pairs: rotation max {rre.max():.2e} deg, median {np.median(rre):.2e}; "
          f"translation max {rte.max():.2e}, median {np.median(rte):.2e}; "
          f"identical (< 1e-3 deg and < 1e-5): {100 * np.mean((rre < 1e-3) & (rte < 1e-5)):.1f}%")


if __name__ == "__main__":
    main()

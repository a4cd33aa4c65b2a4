"""Two `amr eval --out` runs of the same pairs, compared pair by pair: the same successes, and how far
apart their final transforms are (e.g. amr-onnx-K through the bundle against the torch amr-K).

    .venv/bin/python bench/compare_runs.py runs/eval/s4/amr-5_lomatch.json runs/eval/s4/amr-onnx-5_lomatch.json
    .venv/bin/python bench/compare_runs.py A_xl_0.json,A_xl_1.json B_xl.json    # a run split by --part

Each side is one run's file, or its parts joined by commas (`amr eval --part K/N`, or several
pair sets). Prints each run's RR (its primary family), the median RRE / RTE of its successes,
its mean time and steps a pair and, for the bundle's chains, the precision / recall of
`registered`; then the pairs that succeed in one run only with the exact two-sided sign test on
them (McNemar's test: the chance of a split at least this uneven if both runs were equally
good), and the rotation (deg) and translation differences between the two estimates of each
pair: max, median, and the share below 1e-3 deg and 1e-5 (the pair set's units) together.
Times compare only between runs made side by side.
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


def _run_figures(rows: list[dict], ok: np.ndarray) -> str:
    """Median RRE / RTE of the successes, mean time and steps a pair, and `registered`'s precision
    / recall where the rows carry them."""
    text = []
    if ok.any():
        text.append(f"successes' RRE {np.median([r['rre_deg'] for r, s in zip(rows, ok, strict=True) if s]):.3f} deg,"
                    f" RTE {np.median([r['rte'] for r, s in zip(rows, ok, strict=True) if s]):.4f}")
    text.append(f"{np.mean([r['time_s'] for r in rows]):.3f} s a pair")
    info = [r.get("info") or {} for r in rows]
    if all("steps_run" in i for i in info):
        text.append(f"{np.mean([i['steps_run'] for i in info]):.2f} steps")
    if all("registered" in i for i in info):
        registered = np.array([bool(i["registered"]) for i in info])
        precision = ok[registered].mean() if registered.any() else float("nan")
        text.append(f"registered {100 * precision:.1f}% / {100 * registered[ok].mean():.1f}%")
    return ", ".join(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("first", help="a run's --out file, or its parts joined by commas")
    parser.add_argument("second")
    args = parser.parse_args()
    runs = [[json.loads(Path(path).read_text()) for path in side.split(",")] for side in (args.first, args.second)]
    rows = [{(part["pairs"], row["id"]): row for part in run for row in part["rows"]} for run in runs]
    if set(rows[0]) != set(rows[1]):
        raise SystemExit("the two runs evaluated different pairs")
    primary = runs[0][0]["summary"]["primary"]
    ids = sorted(rows[0])
    success = [np.array([bool(r[i]["success"].get(primary)) for i in ids]) for r in rows]
    for name, run, by_id, ok in zip((args.first, args.second), runs, rows, success, strict=True):
        print(f"{name}: {run[0]['method']}, RR {100 * ok.mean():.1f}% ({primary}, {len(ids)} pairs); "
              + _run_figures([by_id[i] for i in ids], ok))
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

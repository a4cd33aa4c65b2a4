"""Chains side by side over pooled `amr eval --out` runs: one markdown table (docs/RESULTS.md).

    python bench/chain_table.py --run amr=runs/s10/eval/amr_lomatch.json,runs/s10/eval/amr_xl.json \
        --run peal=runs/s10/eval/peal_lomatch.json,runs/s10/eval/peal_xl.json [--compare amr,peal]

Each --run NAME=FILE[,FILE...] pools the rows of its files (e.g. synth-lomatch and -xl, 1000
pairs). Columns: pairs, RR (the runs' primary family), RRE and RTE medians over the successes,
mean seconds a pair, mean steps run after X_0 (`info.steps_run`), and the precision and recall
of `registered` against that success. --compare A,B adds the paired difference A - B with the
exact sign test on the discordant pairs and its 95% interval (the rows are matched by pair id).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from compare_runs import sign_test_p


def pooled_rows(files: list[str]) -> dict[str, dict]:
    rows: dict[str, dict] = {}
    for file in files:
        report = json.loads(Path(file).read_text())
        if not report.get("complete", True):
            raise SystemExit(f"{file} is not complete")
        primary = report["summary"]["primary"]
        for row in report["rows"]:
            rows[f"{report['pairs']}|{row['id']}"] = {**row, "ok": bool(row["success"][primary])}
    return rows


def fmt(value: float | None, spec: str) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def summary(rows: dict[str, dict]) -> dict:
    ok = np.array([r["ok"] for r in rows.values()])
    good = [r for r in rows.values() if r["ok"]]
    flags = [(r.get("info") or {}).get("registered") for r in rows.values()]
    flagged = np.array([f is True for f in flags])
    has_flags = any(f is not None for f in flags)
    return {
        "pairs": len(rows), "rr": ok.mean(),
        "rre": float(np.median([r["rre_deg"] for r in good])) if good else None,
        "rte": float(np.median([r["rte"] for r in good])) if good else None,
        "time": float(np.mean([r["time_s"] for r in rows.values()])),
        "steps": float(np.mean([(r.get("info") or {}).get("steps_run", 0) for r in rows.values()])),
        "precision": (ok & flagged).sum() / flagged.sum() if has_flags and flagged.any() else None,
        "recall": (ok & flagged).sum() / ok.sum() if has_flags and ok.any() else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", action="append", required=True, help="NAME=FILE[,FILE...]")
    parser.add_argument("--compare", action="append", default=[], help="A,B: paired difference A - B")
    args = parser.parse_args()
    runs = {}
    for spec in args.run:
        name, files = spec.split("=", 1)
        runs[name] = pooled_rows(files.split(","))
    print("| chain | pairs | RR | RRE med (deg) | RTE med | s / pair | steps | `registered` precision / recall |")
    print("|---|---|---|---|---|---|---|---|")
    for name, rows in runs.items():
        s = summary(rows)
        flag = (f"{fmt(100 * s['precision'] if s['precision'] is not None else None, '.1f')}% / "
                f"{fmt(100 * s['recall'] if s['recall'] is not None else None, '.1f')}%")
        print(f"| {name} | {s['pairs']} | {100 * s['rr']:.1f}% | {fmt(s['rre'], '.2f')} | {fmt(s['rte'], '.3f')} | "
              f"{s['time']:.2f} | {s['steps']:.2f} | {flag} |")
    for spec in args.compare:
        a, b = spec.split(",")
        common = sorted(set(runs[a]) & set(runs[b]))
        first = sum(runs[a][k]["ok"] and not runs[b][k]["ok"] for k in common)
        second = sum(runs[b][k]["ok"] and not runs[a][k]["ok"] for k in common)
        n = len(common)
        diff = (first - second) / n
        half = 1.96 * math.sqrt(max(first + second - (first - second) ** 2 / n, 0.0)) / n
        print(f"\n{a} - {b} over {n} pairs: {100 * diff:+.1f} +- {100 * half:.1f} points; "
              f"{a} only {first}, {b} only {second}, sign test p = {sign_test_p(first, second):.2f}")


if __name__ == "__main__":
    main()

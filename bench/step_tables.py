"""Tables of a K-step chain after each step, from `amr eval` runs of amr-K / peal-K / amr-onnx-K.

    .venv/bin/python bench/step_tables.py --pairs data/benchmarks/synth-lomatch/test \\
        --run amr=runs/eval/s3_amr-5_lomatch.json --run peal=runs/eval/s3_peal-5_lomatch.json \\
        [--steps 0,1,2,5] [--bins] [--stop 0.25,0.01 --stop 0.5,0.02] [--best-inlier-ratio]

A chain method records every step's transform and time (info.step_transforms, step_times_s), and
step k of a K-step run is exactly what the (k)-step method returns (the same models run in the
same order; early stopping only ends the chain once a step no longer moves it, and then the
later steps equal the last one run). So one 5-step run gives the rows for K = 0 (its prior),
1, 2 and 5: each estimate is re-scored against the ground truth with the evaluation's own
scoring, and its time is the encoding plus the steps up to k. Prints a markdown table: RR
(primary family, RMSE < 0.2 m by default), median RRE / RTE of the successes, median time per
pair, and with --bins RR per overlap bin.

--stop ROT,TRANS replays the chain's early stopping at another tolerance (degrees, model units as
in ChainConfig) on the recorded steps: a row ends at the first step that moved the estimate less
than both, which is what the chain would have returned, and the label gives the mean steps run.
It can only stop earlier than the run did, so record the runs with a tolerance of 0
(`--option stop_rotation_deg=0`) to replay any.

--best-inlier-ratio adds a row per run that returns, of X_0..X_K as run, the estimate whose step
had the highest inlier ratio (info.step_inlier_ratios) instead of the last: a chain that keeps
its prior when a step makes the matches worse.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from amr.evaluation.report import summarise
from amr.evaluation.runner import PairResult, score_estimate
from amr.geometry import grid_subsample
from amr.geometry.frames import REFERENCE_VOXEL
from amr.geometry.metrics import DEFAULT_FAMILIES
from amr.io.pairsets import load_pair_set
from amr.runtime.chain import transform_change


def stop_step(transforms: list, step: int, stop: tuple[float, float], scale: float) -> int:
    """The step (<= step) where early stopping at stop = (degrees, model units) ends a chain whose
    step transforms (data units) are `transforms`; scale maps data to model units."""
    for k in range(1, min(step, len(transforms) - 1) + 1):
        moved_rotation, moved_translation = transform_change(np.array(transforms[k]), np.array(transforms[k - 1]))
        if moved_rotation < stop[0] and moved_translation * scale < stop[1]:
            return k
    return step


def step_rows(run: dict, pairs: dict, sampled: dict, step: int, families,
              stop: tuple[float, float] | None = None, best_inlier_ratio: bool = False) -> list[PairResult]:
    """The run's rows re-scored at chain step `step` (clamped to the steps that ran), or where a
    replayed early stop `stop` ends the chain first, or (best_inlier_ratio) at the step up to
    there whose inlier ratio was highest (see the module docstring)."""
    scale = REFERENCE_VOXEL / run["options"]["voxel_size"]
    rows = []
    for row in run["rows"]:
        info = row.get("info") or {}
        transforms, times = info.get("step_transforms"), info.get("step_times_s")
        if row.get("error") or not transforms:
            rows.append(PairResult(row["id"], None, math.nan, math.nan, math.nan,
                                   {f.name: False for f in families}, row.get("overlap"), row["time_s"],
                                   error=row.get("error") or "no step transforms recorded"))
            continue
        last = min(step if stop is None else stop_step(transforms, step, stop, scale), len(transforms) - 1)
        # the chosen step's estimate, but the time of every step run up to `last`
        k = int(np.argmax(info["step_inlier_ratios"][: last + 1])) if best_inlier_ratio else last
        est = np.array(transforms[k])
        rre, rte, rmse, success = score_estimate(est, pairs[row["id"]].T_target_source, sampled[row["id"]],
                                                 families)
        elapsed = info.get("time_encode_s", 0.0) + sum((times or [])[: last + 1])
        rows.append(PairResult(row["id"], est.tolist(), rre, rte, rmse, success, row.get("overlap"), elapsed,
                               info={"steps_run": k}))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=Path, required=True, help="the pair set the runs evaluated")
    parser.add_argument("--run", action="append", required=True, metavar="LABEL=JSON",
                        help="an amr eval --out file of a chain method (repeatable)")
    parser.add_argument("--steps", default="0,1,2,5", help="chain steps to report (0 = the prior)")
    parser.add_argument("--bins", action="store_true", help="add RR per overlap bin")
    parser.add_argument("--best-inlier-ratio", action="store_true",
                        help="add a row that returns the step with the highest inlier ratio")
    parser.add_argument("--stop", action="append", default=[], metavar="ROT,TRANS",
                        help="also replay early stopping at this tolerance (repeatable)")
    args = parser.parse_args()
    stops = [tuple(float(x) for x in spec.split(",")) for spec in args.stop]

    pair_set = load_pair_set(args.pairs)
    runs = [(label, path, json.loads(Path(path).read_text()))
            for label, path in (spec.split("=", 1) for spec in args.run)]
    first = runs[0][2]
    options = first["options"]
    families = [family.scaled(options.get("threshold_scale", 1.0)) for family in DEFAULT_FAMILIES]
    family_names = [f.name for f in families]
    primary = first["summary"]["primary"]
    pairs = {p.id: p for p in pair_set.pairs}
    ids = {row["id"] for row in first["rows"]}
    sampled = {p.id: grid_subsample(p.load_source(), options["voxel_size"]) for p in pair_set.pairs if p.id in ids}

    header = "| method | pairs | RR | RRE med (deg) | RTE med | s / pair |"
    rule = "|---|---|---|---|---|---|"
    table = []
    for label, path, run in runs:
        if {row["id"] for row in run["rows"]} != ids:
            raise SystemExit(f"{path} evaluated other pairs than {runs[0][1]}")
        cases = [(int(s), None, False) for s in args.steps.split(",")]
        last_step = max(c[0] for c in cases)
        cases += [(last_step, stop, False) for stop in stops]
        if args.best_inlier_ratio:
            cases.append((last_step, None, True))
        for step, stop, best in cases:
            rows = step_rows(run, pairs, sampled, step, families, stop, best)
            summary = summarise(rows, family_names, primary)
            fam = summary.family(primary)
            name = f"{label} prior" if step == 0 else f"{label}-{step}"
            if best:
                name += " (best inlier ratio of X_0..X_K)"
            if stop is not None:
                mean_steps = np.mean([r.info["steps_run"] for r in rows if r.error is None])
                name += f" (stop {stop[0]:g} deg, {stop[1]:g}: {mean_steps:.2f} steps)"
            line = (f"| {name} | {summary.num_pairs} | {100 * fam.recall:.1f}% | {fam.rre_median_deg:.2f} | "
                    f"{fam.rte_median:.3f} | {summary.time_median_s:.2f} |")
            if args.bins:
                line += "".join(f" {'-' if n == 0 else f'{100 * r:.1f}%'} |" for _, n, r in summary.overlap_bins if n)
                if not table:
                    labels = [f"{b} (n={n})" for b, n, _ in summary.overlap_bins if n]
                    header += "".join(f" {b} |" for b in labels)
                    rule += "---|" * len(labels)
            table.append(line)
    print("\n".join([header, rule, *table]))


if __name__ == "__main__":
    main()

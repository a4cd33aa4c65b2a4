"""Session 21, issue 16: most wrong answers that the search flag with viewpoints registers on
validation are near misses (RRE 1-13 deg, RMSE 0.2-0.45 m), not flips. Would the
runtime's classical refinement (`refine` icp / gicp, from the returned transform at the run's
voxel) make them right, and what does it do to the right answers it registers? Validation only:
the flag's probabilities out of fold by scene on the 6900 results (as structure_fit.py), the
wrong ones it registers at the shipped threshold and a seeded sample of the right ones.

    OMP_NUM_THREADS=1 .venv/bin/python bench/symmetry_study/near_miss_refine.py \\
        --runs <the 6900> [--right-sample 200] [--threshold 0.753]
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

from amr.evaluation.runner import DEFAULT_FAMILIES, score_estimate  # noqa: E402
from amr.geometry import grid_subsample  # noqa: E402
from amr.runtime.runtime import refine_transform  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", nargs="+", required=True)
    parser.add_argument("--right-sample", type=int, default=200)
    parser.add_argument("--threshold", type=float, default=0.753)
    args = parser.parse_args()
    results = fv.returned_results(args.runs)
    figures, evidence, right, groups = fv._search_rows(args.runs)
    viewed = np.all(np.isfinite(figures), axis=1)
    columns = fv.search_flag_columns(figures, evidence, True)
    held = np.full(len(right), np.nan)
    held[viewed] = fv.boosted_out_of_fold(columns[viewed], right[viewed], groups[viewed], setting=fv.SEARCH_TREES)
    registered = viewed & (held >= args.threshold)
    wrong = np.flatnonzero(registered & ~right)
    rng = np.random.default_rng(0)
    sample = rng.choice(np.flatnonzero(registered & right), size=args.right_sample, replace=False)
    print(f"{registered.sum()} registered out of fold, {len(wrong)} wrong; refining those and {len(sample)} right ones")
    fs = fv.FreeSpace(None)
    for label, indices in (("wrong registered", wrong), ("right registered", sample)):
        for method in ("icp", "gicp"):
            now_right = 0
            for i in indices:
                run, row = results[i]
                src, tgt = fs.clouds(run["pairs"], row["id"], run["options"].get("random_rotation_deg"),
                                     run["options"].get("seed", 0))
                pair = fs.pair_sets[run["pairs"]][row["id"]][1]
                truth = pair.T_target_source
                transform, _ = refine_transform(src, tgt, np.asarray(row["transform"]), method,
                                                float(row["info"]["scale"]["voxel_size"]))
                _, _, _, success = score_estimate(transform, truth, grid_subsample(src, 0.025), DEFAULT_FAMILIES)
                now_right += bool(success["3dmatch_rmse"])
            print(f"  {label} ({len(indices)}), {method}: {now_right} right after refinement", flush=True)


if __name__ == "__main__":
    main()

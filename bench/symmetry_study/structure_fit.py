"""Session 21, issue 16: does the structure of the common view tell the confident wrong answers
(symmetric turns of a room) from right ones? The search flags with and without the structure
figures (STRUCTURE_FEATURES, amr.runtime.verification.structure_checks, computed as the runtime
computes them by fit_verification's FreeSpace and cached in runs/structure_figures.json).
Validation only: for each search flag (with viewpoints; without), out of fold by scene on A + B
at the shipped threshold rule, and fitted on A, scored on B at A's out-of-fold threshold (how a
threshold carries to scenes drawn later), as bench/speed_study/flag_refit_study.py measures the
shipped columns; the four figures of the common view's structure, those and its two of
self-symmetry (all six, shipped), and each alone. Also, for each flag, the figures' medians over
the right results, the wrong ones, and the wrong ones that the flag without them registers out of
fold.

    OMP_NUM_THREADS=1 .venv/bin/python bench/symmetry_study/structure_fit.py \
        --a runs/s18/val_eval/*.json runs/s19/val_eval/data_synth_val_lo_xl2_*.json \
            runs/s19/next/data_synth_val_lo_xl3_*.json \
        --b runs/s20/val_eval/data_synth_val_lo_xl4_*.json [--check-runs runs/s19/val_eval/turned_*.json]
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402


def rows(paths, judged=False):
    """{flag: (columns without the structure figures, (R, 4) structure figures, right, groups)}:
    the rows each flag is fitted on, or (judged) those it judges (without viewpoints, for the
    flag without them)."""
    figures, evidence, right, groups = fv._search_rows(paths)
    searched, structure = evidence[:, :len(fv.SEARCH_FEATURES)], evidence[:, len(fv.SEARCH_FEATURES):]
    viewed = np.all(np.isfinite(figures), axis=1)
    out = {}
    for name, needs_views in (("with viewpoints", True), ("without", False)):
        keep = viewed if needs_views else (~viewed if judged else np.ones(len(right), dtype=bool))
        out[name] = (fv.search_flag_columns(figures, searched, needs_views)[keep], structure[keep], right[keep],
                     groups[keep])
    return out


def score(xa, ya, ga, xb, yb, gb, check=None):
    x, y, g = np.r_[xa, xb], np.r_[ya, yb], np.r_[ga, gb]
    held = fv.boosted_out_of_fold(x, y, g, setting=fv.SEARCH_TREES)
    threshold = fv.registered_threshold(held, y, fv.SEARCH_FLAG_Z)
    held_a = fv.boosted_out_of_fold(xa, ya, ga, setting=fv.SEARCH_TREES)
    threshold_a = fv.registered_threshold(held_a, ya, fv.SEARCH_FLAG_Z)
    model_a = fv.boosted_flag(xa, ya, fv.SEARCH_TREES)
    on_b = model_a.predict_proba(xb)[:, 1]
    if check is not None:  # as fit-flag-search raises it: where the checked results reach the precision
        xc, yc = check
        threshold_a = max(threshold_a, fv.registered_threshold(model_a.predict_proba(xc)[:, 1], yc))
    wrong_b = int(((on_b >= threshold_a) & ~yb).sum())
    return (fv._precision_recall(held, y, threshold), threshold, fv._precision_recall(on_b, yb, threshold_a),
            wrong_b, held, threshold_a)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--a", nargs="+", required=True)
    parser.add_argument("--b", nargs="+", required=True)
    parser.add_argument("--check-runs", nargs="+", default=None,
                        help="as fit-flag-search's: A's threshold raised to where each flag's results there reach 98%%")
    args = parser.parse_args()
    set_a, set_b, names = rows(args.a), rows(args.b), fv.STRUCTURE_FEATURES
    checks = rows(args.check_runs, judged=True) if args.check_runs else None
    for flag in set_a:
        (xa, sa, ya, ga), (xb, sb, yb, gb) = set_a[flag], set_b[flag]
        print(f"{flag}: A {len(ya)} results, B {len(yb)}", flush=True)
        shipped_held = None
        variants = [("session 20's columns", []), ("+ the first four", [0, 1, 2, 3]),
                    ("+ all six (shipped)", list(range(len(names)))),
                    *((f"+ {n}", [i]) for i, n in enumerate(names))]
        for label, chosen in variants:
            check = None
            if checks is not None:
                xc, sc, yc, _ = checks[flag]
                check = (np.c_[xc, sc[:, chosen]], yc)
            (p, r), t, (pb, rb), wrong_b, held, t_a = score(np.c_[xa, sa[:, chosen]], ya, ga,
                                                            np.c_[xb, sb[:, chosen]], yb, gb, check)
            shipped_held = held if shipped_held is None else shipped_held
            print(f"  {label}: out of fold {p:.4f} / {r:.4f} (threshold {t:.3f}); "
                  f"fitted on A, on B {pb:.4f} / {rb:.4f} at {t_a:.3f} ({wrong_b} wrong registered)", flush=True)
        y, s = np.r_[ya, yb], np.r_[sa, sb]
        passed_wrong = ~y & (shipped_held >= fv.registered_threshold(shipped_held, y, fv.SEARCH_FLAG_Z))
        for i, n in enumerate(names):
            print(f"    {n}: median right {np.median(s[y, i]):.3f}, wrong {np.median(s[~y, i]):.3f}, "
                  f"wrong that pass ({passed_wrong.sum()}) {np.median(s[passed_wrong, i]):.3f}")


if __name__ == "__main__":
    main()

"""Session 20, issue 16: the search flags refitted on 4500 validation results, and whether trees
larger than session 18's settings (BOOSTED_FLAG) pay once there are three times the rows. For
each setting and each of the two search flags (with viewpoints: the eleven figures + the
evidence; without: the seven checks + the evidence, on every result): out of fold by scene on
all the runs, at the shipped threshold rule (Wilson lower bound at SEARCH_FLAG_Z >= 98%); and
fitted on --a, scored on --b at --a's out-of-fold threshold (how a threshold carries to scenes
drawn later); with --check-runs, also at the threshold fit-flag-search raises to on those runs.
Validation only. Session 20 ran it twice: A = session 18's and 19's first 2900
results, B = the 1600 of val_lo_xl3 (the first five settings); then A = those 4500, B = the
2400 of val_lo_xl4 (all of them).

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/flag_refit_study.py \
        --a runs/s18/val_eval/*.json runs/s19/val_eval/data_synth_val_lo_xl2_*.json \
        --b runs/s19/next/data_synth_val_lo_xl3_*.json
    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/flag_refit_study.py \
        --a runs/s18/val_eval/*.json runs/s19/val_eval/data_synth_val_lo_xl2_*.json \
            runs/s19/next/data_synth_val_lo_xl3_*.json --b runs/s20/val_eval/data_synth_val_lo_xl4_*.json \
        --check-runs runs/s19/val_eval/turned_*.json
"""
import argparse
import sys

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

SETTINGS = {
    "shipped (depth 2, 150)": fv.BOOSTED_FLAG,
    "depth 2, 300": {**fv.BOOSTED_FLAG, "max_iter": 300},
    "depth 3, 150": {**fv.BOOSTED_FLAG, "max_depth": 3},
    "depth 3, 300": {**fv.BOOSTED_FLAG, "max_depth": 3, "max_iter": 300},
    "depth 3, 300, leaf 40": {**fv.BOOSTED_FLAG, "max_depth": 3, "max_iter": 300, "min_samples_leaf": 40},
    "depth 4, 300, leaf 40": {**fv.BOOSTED_FLAG, "max_depth": 4, "max_iter": 300, "min_samples_leaf": 40},
    "depth 4, 500, leaf 40": {**fv.BOOSTED_FLAG, "max_depth": 4, "max_iter": 500, "min_samples_leaf": 40},
    "depth 5, 300, leaf 80": {**fv.BOOSTED_FLAG, "max_depth": 5, "max_iter": 300, "min_samples_leaf": 80},
}


def flag_sets(paths, judged=False):
    """{flag: (features, right, groups)}: the rows each search flag is fitted on, or (judged) the
    rows it judges (those without a viewpoint for the one without)."""
    figures, evidence, right, groups = fv._search_rows(paths, structure=False)
    viewed = np.all(np.isfinite(figures), axis=1)
    sets = {}
    for name, needs_views in (("with viewpoints", True), ("without", False)):
        rows = viewed if needs_views else (~viewed if judged else np.ones(len(right), dtype=bool))
        sets[name] = (fv.search_flag_columns(figures, evidence, needs_views)[rows], right[rows], groups[rows])
    return sets


parser = argparse.ArgumentParser()
parser.add_argument("--a", nargs="+", required=True)
parser.add_argument("--b", nargs="+", required=True)
parser.add_argument("--check-runs", nargs="+", default=None,
                    help="as fit-flag-search's: the threshold raised to where each flag's results there reach 98%%")
args = parser.parse_args()
set_a, set_b = flag_sets(args.a), flag_sets(args.b)
check = flag_sets(args.check_runs, judged=True) if args.check_runs else None
for flag in set_a:
    (xa, ya, ga), (xb, yb, gb) = set_a[flag], set_b[flag]
    x, y, g = np.r_[xa, xb], np.r_[ya, yb], np.r_[ga, gb]
    print(f"{flag}: A {len(ya)} results, B {len(yb)}, {y.mean():.1%} right", flush=True)
    for name, setting in SETTINGS.items():
        held = fv.boosted_out_of_fold(x, y, g, setting=setting)
        threshold = fv.registered_threshold(held, y, fv.SEARCH_FLAG_Z)
        precision, recall = fv._precision_recall(held, y, threshold)
        held_a = fv.boosted_out_of_fold(xa, ya, ga, setting=setting)
        threshold_a = fv.registered_threshold(held_a, ya, fv.SEARCH_FLAG_Z)
        on_b = fv.boosted_flag(xa, ya, setting).predict_proba(xb)[:, 1]
        precision_b, recall_b = fv._precision_recall(on_b, yb, threshold_a)
        wrong_b = int(((on_b >= threshold_a) & ~yb).sum())
        checked = ""
        if check is not None:
            # the check judges the rows this flag would judge there: with viewpoints, or without any
            xc, yc, _ = check[flag]
            confidences = fv.boosted_flag(x, y, setting).predict_proba(xc)[:, 1]
            raised = max(threshold, fv.registered_threshold(confidences, yc))
            checked = (f"; checked ({len(yc)}), threshold {raised:.3f}: out of fold "
                       + "{:.4f} / {:.4f}".format(*fv._precision_recall(held, y, raised)))
        print(f"  {name}: all out of fold {precision:.4f} / {recall:.4f} (threshold {threshold:.3f}); "
              f"fitted on A, on B {precision_b:.4f} / {recall_b:.4f} ({wrong_b} wrong registered){checked}",
              flush=True)

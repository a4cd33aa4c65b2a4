"""Session 20, issue 16: does the shipped flag lose precision on new scenes because the model fitted
on all rows is surer than the fold models whose out-of-fold probabilities set its threshold? On
the flag with viewpoints (SEARCH_TREES), the threshold from A's out-of-fold probabilities (the
shipped rule), applied on B to (a) the model fitted on all of A (shipped) and (b) the mean of the
ten fold models' logits (the models the threshold was read from). Validation only.

    OMP_NUM_THREADS=2 .venv/bin/python bench/speed_study/flag_fold_average.py \
        --a runs/s18/val_eval/*.json runs/s19/val_eval/data_synth_val_lo_xl2_*.json \
            runs/s19/next/data_synth_val_lo_xl3_*.json --b runs/s20/val_eval/data_synth_val_lo_xl4_*.json
"""
import argparse
import sys

import numpy as np
from sklearn.model_selection import GroupKFold

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402


def viewed_rows(paths):
    figures, evidence, right, groups = fv._search_rows(paths, structure=False)
    viewed = np.all(np.isfinite(figures), axis=1)
    return fv.search_flag_columns(figures, evidence, True)[viewed], right[viewed], groups[viewed]


parser = argparse.ArgumentParser()
parser.add_argument("--a", nargs="+", required=True)
parser.add_argument("--b", nargs="+", required=True)
args = parser.parse_args()
(xa, ya, ga), (xb, yb, _) = viewed_rows(args.a), viewed_rows(args.b)
held, logits_b = np.zeros(len(ya)), []
for train, test in GroupKFold(10).split(xa, ya, ga):
    model = fv.boosted_flag(xa[train], ya[train], fv.SEARCH_TREES)
    held[test] = model.predict_proba(xa[test])[:, 1]
    logits_b.append(model.decision_function(xb))
threshold = fv.registered_threshold(held, ya, fv.SEARCH_FLAG_Z)
print(f"A: {len(ya)} results, out of fold {fv._precision_recall(held, ya, threshold)} at {threshold:.4f}")
full = fv.boosted_flag(xa, ya, fv.SEARCH_TREES).predict_proba(xb)[:, 1]
averaged = 1 / (1 + np.exp(-np.mean(logits_b, axis=0)))
for name, confidences in (("model fitted on all of A", full), ("mean of the fold models' logits", averaged)):
    precision, recall = fv._precision_recall(confidences, yb, threshold)
    wrong = int(((confidences >= threshold) & ~yb).sum())
    print(f"B ({len(yb)}), {name}: precision {precision:.4f}, recall {recall:.4f}, {wrong} wrong registered",
          flush=True)

"""Session 19, issue 16: the flags over the search's evidence on results without viewpoints, and
on turned validation results. Fitted on the 2900 unturned validation results (out of fold by
scene, fit_verification's rule at the precision itself), scored on the 400 turned ones
(synth-lomatch val and val_lo_extra, sources turned up to 180 deg), beside the logistic flag over
the seven figures that judged those results before; then each flag fitted with the turned results
among its rows, scored on each kind. Validation only.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/flag_turned.py
"""
import glob
import sys

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

from amr.runtime.verification import CHECK_FEATURES, Calibration  # noqa: E402

UNTURNED = sorted(glob.glob("runs/s18/val_eval/*.json")) + sorted(glob.glob("runs/s19/val_eval/data_synth_val_lo_xl2_*.json"))
TURNED = sorted(glob.glob("runs/s19/val_eval/turned_*.json"))
K = len(CHECK_FEATURES)


def precision_recall(chosen, right):
    return f"{right[chosen].mean():.4f} / {chosen[right].mean():.4f}"


xu, eu, yu, gu = fv._search_rows(UNTURNED, structure=False)
xt, et, yt, gt = fv._search_rows(TURNED, structure=False)
viewed_t = np.all(np.isfinite(xt), axis=1)
shipped = Calibration.load("/tmp/evaltree/models/indoor/calibration.json")  # session 18's
logistic = np.array([shipped.flag.probability(dict(zip(CHECK_FEATURES, row, strict=True))) for row in xt[:, :K]])
print(f"the logistic flag over the seven figures, on the {len(yt)} turned: "
      f"{precision_recall(logistic >= shipped.registered_threshold, yt)}")
for name, columns in (("seven checks", slice(0, 0)), ("seven checks + the evidence", slice(0, None))):
    fitted, scored = np.c_[xu[:, :K], eu[:, columns]], np.c_[xt[:, :K], et[:, columns]]
    held = fv.boosted_out_of_fold(fitted, yu, gu)
    threshold = fv.registered_threshold(held, yu)
    turned = fv.boosted_flag(fitted, yu).predict_proba(scored)[:, 1] >= threshold
    print(f"{name}, trees: unturned out of fold {precision_recall(held >= threshold, yu)}; on the turned "
          f"{precision_recall(turned, yt)}", flush=True)

# with the turned results among the fitted rows (the scenes of a set are held out together)
viewed_u = np.all(np.isfinite(xu), axis=1)
x, e, y, g = np.r_[xu, xt], np.r_[eu, et], np.r_[yu, yt], np.r_[gu, gt]
turned_rows = np.r_[np.zeros(len(yu), bool), np.ones(len(yt), bool)]
viewed = np.r_[viewed_u, viewed_t]
for name, features, judged in (("eleven figures + the evidence", np.c_[x, e], viewed),
                               ("seven checks + the evidence", np.c_[x[:, :K], e], np.ones(len(y), bool))):
    for fit_rows, label in ((judged & ~turned_rows, "fitted on the unturned"), (judged, "fitted on both")):
        index = np.flatnonzero(fit_rows)
        held = np.full(len(y), np.nan)
        held[index] = fv.boosted_out_of_fold(features[index], y[index], g[index])
        threshold = fv.registered_threshold(held[index], y[index])
        model = fv.boosted_flag(features[index], y[index])
        rest = judged & ~fit_rows
        if rest.any():
            held[rest] = model.predict_proba(features[rest])[:, 1]
        parts = [f"{kind} {precision_recall(held[m] >= threshold, y[m])}"
                 for kind, m in (("unturned", judged & ~turned_rows), ("turned", judged & turned_rows))]
        print(f"{name}, {label}: threshold {threshold:.3f}; " + "; ".join(parts), flush=True)

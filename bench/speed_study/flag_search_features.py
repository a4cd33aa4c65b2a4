"""Session 18, issue 16: does evidence from the search itself lift the boosted flag? Per returned
result of the shipped search on the 1300 validation pairs (runs/s18/val_eval), beside the eleven
verification figures: whether the first chain was accepted, how many chains were refined, the best
verdict score and the best screening score among candidates more than 10 deg or 0.3 m from the
returned transform, and how many screened priors lie within that of it. Out of fold by scene, the
threshold rule of fit_verification. Validation only.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/flag_search_features.py [VAL_RUNS_DIR]
"""
import glob
import sys

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

from amr.geometry.metrics import relative_rotation_error  # noqa: E402


def far(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return relative_rotation_error(a, b) > 10.0 or np.linalg.norm(a[:3, 3] - b[:3, 3]) > 0.3


def search_features(row) -> list[float]:
    search = row["info"]["hypotheses"]
    chosen = np.asarray(row["transform"])
    candidates = search["candidates"]
    refined_far = [c["score"] for c in candidates if c["refined"] and c["score"] is not None and far(c["transform"], chosen)]
    screened = [c for c in candidates if c.get("screen_transform") is not None]
    screened_far = [c["screen_score"] for c in screened if c["screen_score"] is not None and far(c["screen_transform"], chosen)]
    agreeing = sum(not far(c["screen_transform"], chosen) for c in screened)
    return [float(search["stopped_after_first"]), float(search["refined"]), max(refined_far, default=0.0),
            max(screened_far, default=0.0), float(agreeing)]


paths = sorted(glob.glob(f"{sys.argv[1] if len(sys.argv) > 1 else 'runs/s18/val_eval'}/*.json"))
results = fv.returned_results(paths)
x, y, groups = fv.flag_arrays(results)
extra = np.array([search_features(row) for _, row in results])
viewed = np.all(np.isfinite(x), axis=1)
for name, features in (("eleven figures (shipped)", x), ("with the search's evidence", np.c_[x, extra])):
    f, labels, g = features[viewed], y[viewed], groups[viewed]
    held = fv.boosted_out_of_fold(f, labels, g)
    threshold = fv.registered_threshold(held, labels)
    chosen = held >= threshold
    print(f"{name}: {len(labels)} results, threshold {threshold:.3f}: precision {labels[chosen].mean():.4f}, "
          f"recall {chosen[labels].mean():.4f} (out of fold by scene)")
    # fitted on the 500 older validation pairs, scored on the 800 new xl-like ones
    new = np.array(["val_lo_xl" in group for group in g])
    old_held = fv.boosted_out_of_fold(f[~new], labels[~new], g[~new])
    old_threshold = fv.registered_threshold(old_held, labels[~new])
    flagged = fv.boosted_flag(f[~new], labels[~new]).predict_proba(f[new])[:, 1] >= old_threshold
    print(f"  fitted on the old 500, on the new 800: precision {labels[new][flagged].mean():.4f}, "
          f"recall {flagged[labels[new]].mean():.4f}")

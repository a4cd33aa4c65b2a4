"""The flag refitted on what the stop1 search returns on the 500 validation pairs (amr eval rows),
threshold from scene-held-out probabilities; measured on the stop1 test runs."""
import glob
import json
import sys

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv

from amr.runtime.verification import Calibration

names = fv.CHECK_FEATURES
RUNS = sys.argv[1] if len(sys.argv) > 1 else "runs/speed_study"
def rows_of(files):
    out = []
    for f in files:
        d = json.load(open(f))
        for r in d["rows"]:
            out.append({"id": r["id"], "features": {k: r["info"][k] for k in names}, "label": bool(r["success"]["3dmatch_rmse"]),
                        "rre": r["rre_deg"], "registered": bool(r["info"]["registered"]), "confidence": r["info"]["confidence"]})
    return out
val = rows_of(sorted(glob.glob(f"{RUNS}/stop1_data_*.json")))
flag, held = fv._logistic(val, "features", cross_validate=True, groups=[fv.scene_of(r["id"]) for r in val])
right = np.array([r["label"] for r in val])
t = fv.registered_threshold(held, right)
kept = held >= t
print(f"val held out: threshold {t:.3f} precision {right[kept].mean():.3f} recall {kept[right].mean():.3f}")
shipped = Calibration.load("models/indoor/calibration.json")
print("shipped flag on val rows: P {:.3f} R {:.3f}".format(right[[r['registered'] for r in val]].mean(), np.array([r['registered'] for r in val])[right].mean()))
for split in ("lomatch", "xl"):
    test = rows_of(sorted(glob.glob(f"{RUNS}/stop1_{split}_[01].json")))
    y = np.array([r["label"] for r in test])
    p = np.array([flag.probability(r["features"]) for r in test])
    f = p >= t
    off = sum(1 for r, g in zip(test, f, strict=False) if g and r["rre"] > 15)
    s = np.array([r["registered"] for r in test])
    print(f"{split}: refit P {y[f].mean():.3f} R {f[y].mean():.3f} (>15 deg: {off}); shipped P {y[s].mean():.3f} R {s[y].mean():.3f}")

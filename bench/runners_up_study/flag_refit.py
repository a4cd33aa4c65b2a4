"""The flag refitted on what the new search returns on validation (the replay of the validation
records with a calibration), its threshold from scene-held-out probabilities; then measured on
the test records as test_selected.py merges them.

    python bench/runners_up_study/flag_refit.py CALIBRATION OUT.json
"""
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

from amr.runtime.runtime import Runtime  # noqa: E402
from amr.runtime.verification import Calibration  # noqa: E402

calibration = Calibration.load(Path(sys.argv[1]))
runtime = Runtime.load("models/indoor")
val = fv._with_free_space(fv._records(sorted(map(str, Path("runs/s13").glob("verif_*_val_*.jsonl")))
                                      + sorted(map(str, Path("runs/s14").glob("alt_val_*.jsonl")))),
                          runtime, Path("runs/s14/fs_cache_val.jsonl"))
_, returned = fv.replay(val, calibration, *fv.search_policy(calibration))
rows = [{"features": c["features"], "label": bool(c["label"])} for c in returned]
scenes = [fv.scene_of(r["id"]) for r in val]
flag, held = fv._logistic(rows, "features", cross_validate=True, groups=scenes)
right = np.array([r["label"] for r in rows])
threshold = fv.registered_threshold(held, right)
kept = held >= threshold
print(f"validation, scenes held out: threshold {threshold:.3f}, precision {right[kept].mean():.3f}, "
      f"recall {kept[right].mean():.3f} ({len(rows)} returned results)")
old = fv._with_free_space(fv._records([f"runs/s13/test_{s}_{k}.jsonl" for s in ("lomatch", "xl") for k in (0, 1)]
                                      + sorted(map(str, Path("runs/s14").glob("policy_test_*.jsonl")))),
                          runtime, Path("runs/s14/fs_cache_test_all.jsonl"))  # session 13's and the policy run's
refit = dataclasses.replace(calibration, flag=flag, registered_threshold=threshold)
for name, cal in (("given", calibration), ("refitted", refit)):
    _, test_returned = fv.replay(old, cal, *fv.search_policy(cal))
    for split in ("synth-lomatch/test", "synth-lomatch-xl/test"):
        idx = [i for i, r in enumerate(old) if split in r["set"]]
        y = np.array([test_returned[i]["label"] for i in idx], bool)
        f = np.array([cal.registered(test_returned[i]["features"])[1] for i in idx])
        print(json.dumps({"flag": name, "split": split, "registered": int(f.sum()),
                          "precision": round(float(y[f].mean()), 4), "recall": round(float(f[y].mean()), 4)}))
Path(sys.argv[2]).write_text(json.dumps(refit.to_dict(), indent=1) + "\n")

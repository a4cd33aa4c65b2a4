"""Would a classical refinement of the returned candidate turn near misses into successes?"""
import sys
import time

sys.path.insert(0, "bench/runners_up_study")
sys.path.insert(0, "bench")
from pathlib import Path

import numpy as np
from consensus import load
from fit_verification import VOXEL, candidate_label, replay, search_policy

from amr.geometry import grid_subsample
from amr.io.pairsets import load_pair_set
from amr.runtime.runtime import refine_transform
from amr.runtime.verification import Calibration

recs = load(sys.argv[1])
cal = Calibration.load(Path("runs/s14/calibration_s13.json"))  # session 13's, see README.md
s, ret = replay(recs, cal, *search_policy(cal))
pairs = {}
for folder in sorted({r["set"] for r in recs}):
    pairs.update({(folder, p.id): p for p in load_pair_set(folder).pairs})
rng = np.random.default_rng(0)
todo = [(r, c) for r, c in zip(recs, ret, strict=True) if (not c["label"] and c["rmse"] < 1.0) or (c["label"] and rng.random() < float(sys.argv[2]))]
print(len(todo), "pairs", flush=True)
tally = {}
for r, c in todo:
    p = pairs[(r["set"], r["id"])]
    src, tgt = p.load_source(), p.load_target()
    sampled = grid_subsample(src, VOXEL)
    for method in ("icp", "gicp"):
        t0 = time.perf_counter()
        T, info = refine_transform(src, tgt, np.array(c["transform"]), method, VOXEL)
        dt = time.perf_counter() - t0
        rmse, label = candidate_label(T, p.T_target_source, sampled, "rmse", VOXEL)
        key = (method, c["label"], label)
        tally[key] = tally.get(key, 0) + 1
        print(r["id"], method, round(c["rmse"], 3), "->", round(rmse, 3), round(dt, 2), "s", flush=True)
print(tally)

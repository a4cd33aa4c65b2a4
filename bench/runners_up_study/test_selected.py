"""Selected RR of a search on the 1000 low-overlap test pairs: the `collect --policy` records of
the pairs the first chain does not settle, the session-13 exhaustive records of the others (their
first chain is the same computation), replayed with the calibration; and the check that the
replay returns what the runtime returned on every policy record.

    python bench/runners_up_study/test_selected.py CALIBRATION [--refine-top N] POLICY_RECORDS...

--refine-top replays the calibration with another refine_top (at most the one the policy records
ran with: the priors it refines are then a prefix of theirs).
"""
import argparse
import dataclasses
import json
import sys

sys.path.insert(0, "bench")
from pathlib import Path

import fit_verification as fv
import numpy as np
from scipy.stats import binomtest

from amr.runtime.runtime import Runtime
from amr.runtime.verification import Calibration

parser = argparse.ArgumentParser()
parser.add_argument("calibration")
parser.add_argument("--refine-top", type=int)
parser.add_argument("policy_files", nargs="+")
args = parser.parse_args()
cal_path, policy_files = args.calibration, args.policy_files
rt = Runtime.load("models/indoor")
old = fv._with_free_space(fv._records([f"runs/s13/test_{s}_{k}.jsonl" for s in ("lomatch", "xl") for k in (0, 1)]),
                          rt, Path("runs/s13/fs_cache_test.jsonl"))
new = fv._with_free_space(fv._records(policy_files), rt, Path("runs/s14/fs_cache_test_policy.jsonl"))
cal = Calibration.load(Path(cal_path))
if args.refine_top is not None:
    cal = dataclasses.replace(cal, search={**cal.search, "refine_top": args.refine_top})
by_key = {(r["set"], r["id"]): r for r in old}
by_key.update({(r["set"], r["id"]): r for r in new})
records = list(by_key.values())
summary, returned = fv.replay(records, cal, *fv.search_policy(cal))
print("replay", summary)
mismatch = 0
for r, c in zip(records, returned, strict=True):
    if "chosen" in r and not r.get("exhaustive", True):
        mismatch += r["candidates"].index(c) != r["chosen"]
print("policy records", len(new), "replay != runtime on", mismatch,
      "(meaningful when the calibration is the one the records ran under)")
old_by_key = {(r["set"], r["id"]): r for r in old}
bound = 0
for r in records:
    o = old_by_key[(r["set"], r["id"])]
    bound += any(c.get("label", False) for c in r["candidates"]) or any(c["label"] for c in o["candidates"])
print("oracle lower bound (every winner refined in s13's records, or a candidate the new search refined, right)",
      bound / len(records))
shipped = Calibration.load(Path("runs/s14/calibration_s13.json"))  # session 13's, see README.md
base, base_returned = fv.replay(old, shipped, *fv.search_policy(shipped))
for name in ("synth-lomatch/test", "synth-lomatch-xl/test", ""):
    idx = [i for i, r in enumerate(records) if name in r["set"]]
    sel = np.mean([returned[i]["label"] for i in idx])
    bidx = {(old[i]["set"], old[i]["id"]): base_returned[i]["label"] for i in range(len(old))}
    b = np.mean([bidx[(records[i]["set"], records[i]["id"])] for i in idx])
    single = np.mean([records[i]["candidates"][0]["label"] for i in idx])
    gained = sum(returned[i]["label"] and not bidx[(records[i]["set"], records[i]["id"])] for i in idx)
    lost = sum(bidx[(records[i]["set"], records[i]["id"])] and not returned[i]["label"] for i in idx)
    flagged = np.array([cal.registered(returned[i]["features"])[1] for i in idx])
    right = np.array([returned[i]["label"] for i in idx], bool)
    print(json.dumps({"set": name or "both", "pairs": len(idx), "single": round(single, 4), "shipped": round(b, 4),
                      "selected": round(sel, 4), "gained": int(gained), "lost": int(lost),
                      "registered": int(flagged.sum()), "precision": round(float(right[flagged].mean()), 4),
                      "recall": round(float(flagged[right].mean()), 4),
                      # paired against session 13's search: the standard error of the difference and the
                      # sign test over the pairs only one of them registers
                      "paired_se": round(float(np.sqrt(gained + lost) / len(idx)), 4),
                      "sign_test_p": float(binomtest(int(gained), int(gained + lost)).pvalue) if gained + lost else None}))
refined = [sum(1 for c in r["candidates"] if c.get("features")) for r in new]
print("searched pairs", len(new), "chains a searched pair", round(float(np.mean(refined)), 3),
      "mean s a searched pair", round(float(np.mean([r["time_s"] for r in new])), 2))

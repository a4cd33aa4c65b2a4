"""Paired comparison of amr eval runs on the same pairs: RR, median RRE/RTE of successes, time, steps, registered."""
import json
import sys

import numpy as np

runs = {}
for arg in sys.argv[1:]:
    name, _, paths = arg.partition("=")
    rows = {}
    for p in paths.split(","):
        d = json.load(open(p))
        for r in d["rows"]:
            rows[(d["pairs"], r["id"])] = r
    runs[name] = rows
names = list(runs)
keys = sorted(set.intersection(*(set(r) for r in runs.values())))
base = runs[names[0]]
print(f"{len(keys)} pairs in all runs")
print(f"{'run':<12} {'RR':>6} {'RRE med':>8} {'RTE med':>8} {'s/pair':>7} {'x':>5} {'steps':>6} {'reg P/R':>12} {'only':>5} {'lost':>5}")
t0 = np.mean([base[k]["time_s"] for k in keys])
for n in names:
    rows = runs[n]
    ok = np.array([rows[k]["success"]["3dmatch_rmse"] for k in keys])
    ok0 = np.array([base[k]["success"]["3dmatch_rmse"] for k in keys])
    rre = np.median([rows[k]["rre_deg"] for k, s in zip(keys, ok, strict=False) if s])
    rte = np.median([rows[k]["rte"] for k, s in zip(keys, ok, strict=False) if s])
    t = np.mean([rows[k]["time_s"] for k in keys])
    steps = np.mean([rows[k]["info"]["steps_run"] for k in keys])
    reg = np.array([bool(rows[k]["info"]["registered"]) for k in keys])
    p = ok[reg].mean() if reg.any() else float("nan")
    rc = reg[ok].mean()
    print(f"{n:<12} {ok.mean():>6.1%} {rre:>8.3f} {rte:>8.4f} {t:>7.3f} {t / t0:>5.2f} {steps:>6.2f} {p:>6.1%}/{rc:<5.1%} {int((ok & ~ok0).sum()):>5} {int((~ok & ok0).sum()):>5}")

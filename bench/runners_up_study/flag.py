"""Does search-level evidence (margin to the runner-up, agreement between hypotheses, whether the
first chain was accepted) make `registered` better? Fit on validation (out of fold by scene),
then measure once on test."""
import sys

sys.path.insert(0, "bench/runners_up_study")
sys.path.insert(0, "bench")
from pathlib import Path

import numpy as np
from consensus import close, load, pool_of
from fit_verification import (
    _records,
    _with_free_space,
    registered_threshold,
    scene_of,
    search_policy,
)
from sklearn.linear_model import LogisticRegression

from amr.runtime.runtime import Runtime
from amr.runtime.verification import FREE_SPACE_FEATURES, Calibration

cal = Calibration.load(Path("runs/s14/calibration_s13.json"))  # session 13's, see README.md
h, top, acc = search_policy(cal)[:3]

def logit(p):
    p = np.clip(p, 1e-6, 1 - 1e-6)
    return float(np.log(p / (1 - p)))

def rows_of(recs):
    out = []
    for r in recs:
        cs = r["candidates"]
        first_ok = cal.candidate_score(cs[0]["features"]) >= acc
        pool = pool_of(r, cal, top, acc)
        chosen = max(pool, key=lambda c: (cal.candidate_score(c["features"]), c["num_inliers"]))
        scores = sorted((logit(cal.candidate_score(c["features"])) for c in pool), reverse=True)
        margin = scores[0] - scores[1] if len(scores) > 1 else 5.0
        f = chosen["features"]
        has = all(k in f for k in FREE_SPACE_FEATURES)
        agree = sum(close(chosen["transform"], c["screen_transform"], 10, 0.3) for c in cs[1:]) if not first_ok else -1
        x = [logit(cal.confidence(f)), logit(cal.candidate_score(f)), float(first_ok), min(margin, 5.0),
             max(agree, 0) / 11, float(agree < 0)]
        x += [f[k] if has else 0.0 for k in FREE_SPACE_FEATURES] + [float(has)]
        out.append((x, bool(chosen["label"]), (r["set"], scene_of(r["id"]))))
    return out

def pr(conf, y, t):
    flag = conf >= t
    return (y[flag].mean() if flag.any() else float("nan")), flag[y].mean(), int((~y & flag).sum())

val = _with_free_space(_records([f"runs/s13/verif_{s}_val_{k}.jsonl" for s in ("lomatch", "lo_extra", "match") for k in (0, 1)]),
                       Runtime.load("models/indoor"), Path("runs/s13/fs_cache.jsonl"))
vr = rows_of(val)
X = np.array([x for x, _, _ in vr])
y = np.array([label for _, label, _ in vr])
g = [s for _, _, s in vr]
scenes = sorted(set(g))
perm = np.random.default_rng(0).permutation(len(scenes))
fold = np.array([dict((scenes[j], i % 10) for i, j in enumerate(perm))[s] for s in g])
sets = {"shipped": [0], "search": [0, 1, 2, 3, 4, 5], "search+fs": list(range(X.shape[1]))}
models = {}
for name, cols in sets.items():
    oof = np.zeros(len(y))
    for k in range(10):
        m = LogisticRegression(C=1.0, max_iter=2000).fit(X[fold != k][:, cols], y[fold != k])
        oof[fold == k] = m.predict_proba(X[fold == k][:, cols])[:, 1]
    t = registered_threshold(oof, y)
    models[name] = (LogisticRegression(C=1.0, max_iter=2000).fit(X[:, cols], y), cols, t)
    print("val OOF", name, "threshold", round(t, 3), "precision/recall/wrong", pr(oof, y, t))
if len(sys.argv) > 1:
    test = load("test")
    tr = rows_of(test)
    Xt = np.array([x for x, _, _ in tr])
    yt = np.array([label for _, label, _ in tr])
    print("test shipped flag", pr(np.array([1 / (1 + np.exp(-x[0])) for x in Xt]), yt, cal.registered_threshold))
    for name, (m, cols, t) in models.items():
        print("test", name, pr(m.predict_proba(Xt[:, cols])[:, 1], yt, t))

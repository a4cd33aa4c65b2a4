"""A conditional-logit ranker (softmax over a pair's refined candidates) against the pointwise verdict."""
import sys

sys.path.insert(0, "bench/runners_up_study")
sys.path.insert(0, "bench")
from pathlib import Path

import consensus
import numpy as np
from consensus import load
from fit_verification import _records, _with_free_space, scene_of, search_policy
from scipy.optimize import minimize

from amr.runtime.runtime import Runtime
from amr.runtime.verification import CHECK_FEATURES, FREE_SPACE_FEATURES, Calibration

cal = Calibration.load(Path("runs/s14/calibration_s13.json"))  # session 13's, see README.md
REL = ("log_inliers", "inlier_ratio", "feature_agreement", "overlap_src", "overlap_tgt")

def logit(p):
    p = np.clip(p, 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))

def vec(c, pool):
    f = c["features"]
    has = all(k in f for k in FREE_SPACE_FEATURES)
    x = [logit(cal.candidate_score(f))] + [f[k] for k in CHECK_FEATURES]
    x += [f[k] if has else 0.0 for k in FREE_SPACE_FEATURES] + [float(has)]
    x += [f[k] - max(o["features"][k] for o in pool) for k in REL]
    return np.array(x)

def pool_of(r, top, acc):
    return consensus.pool_of(r, cal, top, acc)

def fit(recs, l2):
    groups = []
    for r in recs:
        pool = [c for c in r["candidates"] if c["features"]]
        y = np.array([c["label"] for c in pool], bool)
        if y.any() and not y.all():
            groups.append((np.stack([vec(c, pool) for c in pool]), y))
    X = np.concatenate([g[0] for g in groups])
    mu, sd = X.mean(0), X.std(0) + 1e-9
    groups = [((x - mu) / sd, y) for x, y in groups]
    def nll(w):
        loss, grad = l2 * w @ w, 2 * l2 * w
        for x, y in groups:
            s = x @ w
            s -= s.max()
            p = np.exp(s)
            p /= p.sum()
            py = p[y].sum()
            loss -= np.log(py)
            grad -= (p[y] / py) @ x[y] - p @ x
        return loss, grad
    w = minimize(nll, np.zeros(X.shape[1]), jac=True, method="L-BFGS-B").x
    return lambda x: ((x - mu) / sd) @ w, w

def select(recs, score, top, acc):
    ok = 0
    for r in recs:
        pool = pool_of(r, top, acc)
        ok += max(pool, key=lambda c: score(vec(c, pool)))["label"]
    return ok / len(recs)

val = _with_free_space(_records([f"runs/s13/verif_{s}_val_{k}.jsonl" for s in ("lomatch", "lo_extra", "match") for k in (0, 1)]),
                       Runtime.load("models/indoor"), Path("runs/s13/fs_cache.jsonl"))
h, top, acc = search_policy(cal)[:3]


def base(x):
    return x[0]


print("val verdict", select(val, base, top, acc), "refine-all", select(val, base, 11, None))
scenes = sorted({(r["set"], scene_of(r["id"])) for r in val})
perm = np.random.default_rng(0).permutation(len(scenes))
fold_of = {scenes[j]: i % 10 for i, j in enumerate(perm)}
for l2 in (0.003, 0.01, 0.1):
    for t, a in ((top, acc), (4, acc), (11, acc), (11, None)):
        ok = 0
        for fold in range(10):
            held = [r for r in val if fold_of[(r["set"], scene_of(r["id"]))] == fold]
            train = [r for r in val if fold_of[(r["set"], scene_of(r["id"]))] != fold]
            score, _ = fit(train, l2)
            ok += select(held, score, t, a) * len(held)
        print("l2", l2, "top", t, a, "OOF ranker", ok / len(val), "verdict", select(val, base, t, a), flush=True)
if len(sys.argv) > 1 and sys.argv[1] == "test":
    test = load("test")
    score, w = fit(val, float(sys.argv[2]))
    print("weights", np.round(w, 2))
    for t, a in ((top, acc), (4, acc), (11, acc), (11, None)):
        print("test top", t, "verdict", select(test, base, t, a), "ranker", select(test, score, t, a))

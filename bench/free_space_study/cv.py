import json
import sys

import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import GroupKFold
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

rows = json.load(open(sys.argv[1]))
names = [
    "log_inliers",
    "inlier_ratio",
    "overlap_src",
    "overlap_tgt",
    "residual",
    "normal_agreement",
    "feature_agreement",
]
X7 = np.array([[r[4][n] for n in names] for r in rows])
y = np.array([r[1] for r in rows])
g = np.array([r[0] for r in rows])
v = np.array([[r[2], r[3]] for r in rows])


def feats(kind):
    if kind == "7":
        return X7
    if kind == "7+v":
        return np.c_[X7, v.max(1), v.min(1)]
    if kind == "7+logv":
        return np.c_[X7, np.log(v.max(1) + 1e-3), np.log(v.min(1) + 1e-3)]


def oof(X):
    p = np.zeros(len(y))
    for tr, te in GroupKFold(10).split(X, y, g):
        m = make_pipeline(StandardScaler(), LogisticRegression(C=1.0, max_iter=2000)).fit(
            X[tr], y[tr]
        )
        p[te] = m.predict_proba(X[te])[:, 1]
    return p


def recall_at(p, prec=0.98):
    order = np.argsort(-p)
    tp = np.cumsum(y[order])
    k = np.arange(1, len(y) + 1)
    ok = tp / k >= prec
    return (tp[ok].max() / y.sum()) if ok.any() else 0.0


for kind in ["7", "7+v", "7+logv"]:
    p = oof(feats(kind))
    print(
        kind,
        "recall@98%",
        round(recall_at(p), 3),
        "@99%",
        round(recall_at(p, 0.99), 3),
        "@95%",
        round(recall_at(p, 0.95), 3),
    )
    # selection: per pair pick the max-p candidate among all candidates -> right?
    sel = {}
    for gi, pi, yi in zip(g, p, y, strict=True):
        if gi not in sel or pi > sel[gi][0]:
            sel[gi] = (pi, yi)
    print(
        "   pick-best among all refined candidates: RR",
        np.mean([s[1] for s in sel.values()]),
        "oracle",
        np.mean([y[g == gi].any() for gi in sel]),
    )

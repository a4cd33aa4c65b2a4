import json
import sys

import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

names = [
    "log_inliers",
    "inlier_ratio",
    "overlap_src",
    "overlap_tgt",
    "residual",
    "normal_agreement",
    "feature_agreement",
]


def load(f):
    rows = json.load(open(f))
    y = np.array([r[1] for r in rows])
    X7 = np.array([[r[4][n] for n in names] for r in rows])
    a = np.array([r[2] for r in rows])
    b = np.array([r[3] for r in rows])
    return X7, a, b, y


def feats(X7, a, b, kind):
    if kind == "7":
        return X7
    if kind == "7+v":
        return np.c_[X7, a[:, 0], b[:, 0]]
    if kind == "7+v+cov":
        return np.c_[X7, a[:, 0], b[:, 0], a[:, 1], b[:, 1]]
    if kind == "7+v+cov+behind":
        return np.c_[X7, a[:, 0], b[:, 0], a[:, 1], b[:, 1], a[:, 2], b[:, 2]]


tr = load(sys.argv[1])
te = load(sys.argv[2])
for kind in ["7", "7+v", "7+v+cov", "7+v+cov+behind"]:
    m = make_pipeline(StandardScaler(), LogisticRegression(C=1.0, max_iter=2000)).fit(
        feats(*tr[:3], kind), tr[3]
    )
    ptr = m.predict_proba(feats(*tr[:3], kind))[:, 1]
    # threshold for 98% precision on train (in-sample) then applied to test
    order = np.argsort(-ptr)
    tp = np.cumsum(tr[3][order])
    k = np.arange(1, len(ptr) + 1)
    ok = np.where(tp / k >= 0.98)[0]
    thr = ptr[order][ok.max()] if len(ok) else 1.0
    p = m.predict_proba(feats(*te[:3], kind))[:, 1]
    reg = p >= thr
    y = te[3]
    print(
        kind,
        f"thr {thr:.3f} test: registered {reg.sum()} precision {y[reg].mean():.3f} recall {reg[y].mean():.3f}",
    )

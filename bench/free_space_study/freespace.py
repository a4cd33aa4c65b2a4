"""Ad hoc: does a free-space violation feature separate right from wrong candidates? (val records)"""

import glob
import json
import sys

import numpy as np
from sklearn.metrics import roc_auc_score

from amr.io.pairsets import load_pair_set

BIN_DEG = float(sys.argv[1]) if len(sys.argv) > 1 else 1.0
MARGIN = float(sys.argv[2]) if len(sys.argv) > 2 else 0.1


def bins(points, bin_deg):
    r = np.linalg.norm(points, axis=1)
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0])) + 180.0
    el = np.degrees(np.arcsin(np.clip(points[:, 2] / np.maximum(r, 1e-9), -1, 1))) + 90.0
    na = int(np.ceil(360 / bin_deg))
    idx = np.minimum((el / bin_deg).astype(int), int(180 / bin_deg)) * na + np.minimum(
        (az / bin_deg).astype(int), na - 1
    )
    return idx, r


def range_image(points, bin_deg):
    idx, r = bins(points, bin_deg)
    depth = np.full(idx.max() + 1, np.inf)
    np.minimum.at(depth, idx, r)
    return depth


def violations(moved, depth, bin_deg, margin):
    idx, r = bins(moved, bin_deg)
    ok = idx < len(depth)
    d = np.full(len(moved), np.inf)
    d[ok] = depth[idx[ok]]
    seen = np.isfinite(d)
    if not seen.any():
        return 0.0, 0.0
    front = seen & (r < d - margin)
    return float(front.sum() / seen.sum()), float(front.mean())


sets = {}
rows = []
for path in sorted(glob.glob("runs/s8/verif_*_val_*.jsonl")):
    for line in open(path):
        rec = json.loads(line)
        if rec["set"] not in sets:
            sets[rec["set"]] = {p.id: p for p in load_pair_set(rec["set"]).pairs}
        pair = sets[rec["set"]][rec["id"]]
        src, tgt = pair.load_source().astype(np.float64), pair.load_target().astype(np.float64)
        dt, ds = range_image(tgt, BIN_DEG), range_image(src, BIN_DEG)
        for c in rec["candidates"]:
            if c.get("transform") is None:
                continue
            T = np.array(c["transform"])
            moved = src @ T[:3, :3].T + T[:3, 3]
            inv = np.linalg.inv(T)
            back = tgt @ inv[:3, :3].T + inv[:3, 3]
            v1, _ = violations(moved, dt, BIN_DEG, MARGIN)
            v2, _ = violations(back, ds, BIN_DEG, MARGIN)
            rows.append((rec["id"], c["label"], v1, v2, c["features"]))
labels = np.array([r[1] for r in rows])
vmax = np.array([max(r[2], r[3]) for r in rows])
vmean = np.array([(r[2] + r[3]) / 2 for r in rows])
print(f"bin {BIN_DEG} deg margin {MARGIN} m: {len(rows)} candidates, {labels.mean():.2f} right")
print(
    "AUC (lower = right): vmax",
    1 - roc_auc_score(labels, vmax),
    "vmean",
    1 - roc_auc_score(labels, vmean),
)
for name in [
    "log_inliers",
    "inlier_ratio",
    "overlap_src",
    "residual",
    "normal_agreement",
    "feature_agreement",
]:
    x = np.array([r[4][name] for r in rows])
    print(" AUC", name, roc_auc_score(labels, x))
print(
    "right: vmax median",
    np.median(vmax[labels]),
    "p90",
    np.percentile(vmax[labels], 90),
    " wrong: median",
    np.median(vmax[~labels]),
    "p10",
    np.percentile(vmax[~labels], 10),
)
np.save(f"runs/s10/fs/rows_{BIN_DEG}_{MARGIN}.npy", np.array([(r[1], r[2], r[3]) for r in rows]))
json.dump(
    [[r[0], r[1], r[2], r[3], r[4]] for r in rows],
    open(f"runs/s10/fs/rows_{BIN_DEG}_{MARGIN}.json", "w"),
)

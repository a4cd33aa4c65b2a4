"""Validation only: how far the wrong returned answers turn the true up direction (ground truth up,
an upper bound on what an up-agreement feature could tell)."""
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv

from amr.io.pairsets import load_pair_set
from amr.runtime.verification import Calibration

cal = Calibration.load(Path("models/indoor/calibration.json"))
paths = sorted(map(str, Path("runs/s13").glob("verif_*_val_*.jsonl"))) + sorted(map(str, Path("runs/s14").glob("alt_val_*.jsonl")))
val = fv._records(paths)
_, returned = fv.replay(val, cal, *fv.search_policy(cal))
frags, gts = {}, {}
rows = []
for r, c in zip(val, returned, strict=False):
    root = Path(r["set"])
    if root not in frags:
        frags[root] = json.loads((root / "fragments.json").read_text())["fragments"]
        ps = load_pair_set(root)
        for p in ps.pairs:
            gts[(str(root), p.id)] = (p, )
    pair = gts[(str(root), r["id"])][0]
    tgt_rel = str(Path(pair.target).relative_to(root))
    pose_t = np.array(frags[root][tgt_rel]["pose_in_scene"])
    up_t = pose_t[:3, :3].T @ np.array([0, 0, 1.0])
    gt = np.asarray(pair.T_target_source)
    est = np.array(c["transform"])
    E = est[:3, :3] @ gt[:3, :3].T
    up_err = np.degrees(np.arccos(np.clip((E @ up_t) @ up_t, -1, 1)))
    rot_err = np.degrees(np.arccos(np.clip((np.trace(E) - 1) / 2, -1, 1)))
    conf = cal.registered(c["features"])
    rows.append((bool(c["label"]), float(conf[1]) if isinstance(conf[1], (float, np.floating)) else conf, up_err, rot_err, r["id"]))
json.dump(rows, open(sys.argv[1] if len(sys.argv) > 1 else "up_oracle.json", "w"))
wrong = [x for x in rows if not x[0]]
print(len(rows), "returned,", len(wrong), "wrong")
for lo, hi in ((0, 10), (10, 30), (30, 90), (90, 181)):
    print(f"wrong with up error {lo}-{hi} deg: {sum(lo <= x[2] < hi for x in wrong)}")
print("right answers' up error median {:.2f}, 95th {:.2f}".format(*tuple(np.percentile([x[2] for x in rows if x[0]], [50, 95]))))

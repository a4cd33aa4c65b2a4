import json
import sys

import numpy as np

from amr.io.pairsets import load_pair_set
from amr.runtime.verification import _bins, _nearest_per_bin


def stats(moved, pts_viewer):
    depth = _nearest_per_bin(*_bins(pts_viewer))
    idx, r = _bins(moved)
    d = depth[idx]
    seen = np.isfinite(d)
    if not seen.any():
        return 0.0, 0.0, 0.0
    front = seen & (r < d - 0.1)
    behind = seen & (r > d + 0.5)
    return front.sum() / seen.sum(), seen.mean(), behind.sum() / seen.sum()


rep = json.load(open(sys.argv[1]))
pairs = {p.id: p for p in load_pair_set(rep["pairs"]).pairs}
prim = rep["summary"]["primary"]
out = []
for r in rep["rows"][: int(sys.argv[3]) if len(sys.argv) > 3 else None]:
    p = pairs[r["id"]]
    src, tgt = p.load_source().astype(float), p.load_target().astype(float)
    T = np.array(r["transform"])
    inv = np.linalg.inv(T)
    a = stats(src @ T[:3, :3].T + T[:3, 3], tgt)
    b = stats(tgt @ inv[:3, :3].T + inv[:3, 3], src)
    out.append(
        [
            r["id"],
            bool(r["success"][prim]),
            list(a),
            list(b),
            {
                k: r["info"][k]
                for k in [
                    "log_inliers",
                    "inlier_ratio",
                    "overlap_src",
                    "overlap_tgt",
                    "residual",
                    "normal_agreement",
                    "feature_agreement",
                ]
            },
        ]
    )
json.dump(out, open(sys.argv[2], "w"))
print(len(out))

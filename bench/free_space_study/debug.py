import json
import sys

import numpy as np

sys.path.insert(0, "bench")  # fit_verification
from fit_verification import FreeSpace

from amr.runtime.runtime import RegistrationOptions, Runtime
from amr.runtime.verification import (
    CHECK_FEATURES,
    FREE_SPACE_MARGIN,
    Calibration,
    _bins,
    _nearest_per_bin,
)

cal = Calibration.load(sys.argv[2] if len(sys.argv) > 2 else "runs/s10/fs/calibration.json")
fs = FreeSpace(Runtime.load())
run = json.load(open(sys.argv[1]))
prim = run["summary"]["primary"]
rot, seed = run["options"].get("random_rotation_deg"), run["options"].get("seed", 0)
for row in run["rows"]:
    info = row["info"]
    feats = {n: info[n] for n in CHECK_FEATURES}
    src, tgt = fs.clouds(run["pairs"], row["id"], rot, seed)
    s, t, _ = fs.runtime.encode_pair(
        src.astype(np.float64), tgt.astype(np.float64), RegistrationOptions()
    )

    def hid(c):
        o = c.frame.to_model(np.zeros((1, 3)))[0]
        i, r = _bins(c.points_f - o)
        return float(np.mean(r > _nearest_per_bin(i, r)[i] + FREE_SPACE_MARGIN))

    ch = fs.features(run["pairs"], row["id"], row["transform"], rot, seed)
    conf, reg = cal.registered({**feats, **(ch or {})})
    old = cal.confidence(feats)
    if reg and not row["success"][prim]:
        print(
            f"{row['id'][:30]:30s} ok={row['success'][prim]!s:5} rre={row['rre_deg']:7.1f} hid=({hid(s):.3f},{hid(t):.3f}) fs={ {k: round(v, 3) for k, v in ch.items()} if ch else None } conf={conf:.3f} reg={reg} old={old:.3f}"
        )

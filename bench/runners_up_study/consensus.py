"""Does agreement between hypotheses tell the right one? support(c) = how many other screened
priors / refined candidates land within (deg, m) of c."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, "bench")
from fit_verification import _records, _with_free_space, search_policy  # noqa
from amr.runtime.runtime import Runtime
from amr.runtime.verification import Calibration

def load(which):
    if which == "val":
        recs = _records([f"runs/s13/verif_{s}_val_{k}.jsonl" for s in ("lomatch", "lo_extra") for k in (0, 1)])
        cache = "runs/s13/fs_cache.jsonl"
    else:
        recs = _records([f"runs/s13/test_{s}_{k}.jsonl" for s in ("lomatch", "xl") for k in (0, 1)])
        cache = "runs/s13/fs_cache_test.jsonl"
    return _with_free_space(recs, Runtime.load("models/indoor"), Path(cache))

def close(a, b, deg, m):
    a, b = np.asarray(a), np.asarray(b)
    r = a[:3, :3].T @ b[:3, :3]
    ang = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    return ang < deg and np.linalg.norm(a[:3, 3] - b[:3, 3]) < m

def support(record, c, deg, m):
    others = [x["screen_transform"] for x in record["candidates"][1:] if x["screen_transform"] is not None]
    others += [record["candidates"][0]["transform"]]
    return sum(close(c["transform"], o, deg, m) for o in others)

def pool_of(record, cal, top, accept):
    """The candidates the search refines on a session-13 record: the first, then the screened
    rotations in screen order until `top` or one scores >= accept."""
    cs = record["candidates"]
    pool = [cs[0]]
    if not (accept is not None and cal.candidate_score(cs[0]["features"]) >= accept):
        scr = sorted(cs[1:], key=lambda c: (-cal.screen_score(c["screen_features"]), c["rotation_index"]))
        for c in scr[:top]:
            pool.append(c)
            if accept is not None and cal.candidate_score(c["features"]) >= accept:
                break
    return pool


def run(recs, cal, w, deg, m, top=None, acc="cal"):
    h, t, a = search_policy(cal)[:3]
    top = t if top is None else top
    a = a if acc == "cal" else acc
    ok = 0
    for r in recs:
        pool = pool_of(r, cal, top, a)
        def key(c, r=r, pool=pool):
            p = np.clip(cal.candidate_score(c["features"]), 1e-6, 1 - 1e-6)
            return np.log(p / (1 - p)) + (w * support(r, c, deg, m) if len(pool) > 1 else 0)
        ok += max(pool, key=key)["label"]
    return ok / len(recs)

if __name__ == "__main__":
    recs = load(sys.argv[1])
    cal = Calibration.load(Path("runs/s14/calibration_s13.json"))  # session 13's, see README.md
    for deg, m in ((5, 0.2), (10, 0.3), (20, 0.5)):
        for w in (0, 0.5, 1, 2, 4):
            print(deg, m, w, run(recs, cal, w, deg, m), run(recs, cal, w, deg, m, top=11, acc=None), flush=True)

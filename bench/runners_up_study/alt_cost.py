"""What the runners-up cost the base LGR on pairs the first chain settles (synth-match test).

    python bench/runners_up_study/alt_cost.py N [--no-filter]

--no-filter refines every hypothesis examined (no pass over those sharing a kept pose's inliers):
the cost before the filter.
"""
import sys
import time

import amr.geometry.lgr as lgr
from amr.geometry import local_to_global_registration
from amr.io.pairsets import load_pair_set
from amr.runtime.chain import register_step
from amr.runtime.runtime import Runtime

if "--no-filter" in sys.argv:
    lgr.ALTERNATIVE_MAX_SHARED = 1.0  # a share never above the whole: nothing is passed over
rt = Runtime.load("models/indoor")
cfg = rt.manifest.chain
ratios = []
for pair in load_pair_set("data/benchmarks/synth-match/test").pairs[:int(sys.argv[1])]:
    src, tgt = rt.encode(pair.load_source(), 0.025, "s"), rt.encode(pair.load_target(), 0.025, "t")
    corr = register_step(rt.networks, cfg, 0, src, tgt, None).correspondences
    t = {}
    for a in (0, 2, 0, 2):
        t0 = time.perf_counter()
        r = local_to_global_registration(corr, cfg.lgr, alternatives=a)
        t.setdefault(a, []).append(time.perf_counter() - t0)
    print(pair.id, len(corr), "lgr ms", round(1e3 * min(t[0]), 1), "with 2 runners-up", round(1e3 * min(t[2]), 1), len(r.alternatives), flush=True)

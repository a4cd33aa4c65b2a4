"""Session 16: the head graphs of two bundles on the same feeds (one merged 3DMatch-size pair of
bench/latency.py, all anchors on for the step head), alternated 12 times: best and median ms.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/head_ab.py BUNDLE_A BUNDLE_B [PAIR_INDEX]
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, "bench")
from latency import merged_pairs  # noqa: E402

from amr.options import RegistrationOptions  # noqa: E402
from amr.runtime.onnx_networks import cloud_feed  # noqa: E402
from amr.runtime.runtime import Runtime  # noqa: E402

runtimes = {name: Runtime.load(name) for name in sys.argv[1:3]}
first = runtimes[sys.argv[1]]
[(_, src_points, tgt_points)] = merged_pairs(Path("data/benchmarks/synth-match/test"), 1,
                                            int(sys.argv[3]) if len(sys.argv) > 3 else 3)
src, tgt, _ = first.encode_pair(src_points, tgt_points, RegistrationOptions())
print(f"superpoints {len(src.points_c)}, {len(tgt.points_c)}")
# each bundle's own codes (the cache is keyed by the structure settings, projected or not)
feeds = {name: {**cloud_feed("src", src, r.networks.structure_codes(src)),
                **cloud_feed("tgt", tgt, r.networks.structure_codes(tgt))} for name, r in runtimes.items()}
for step_model in sorted(first.networks.heads):
    times = {name: [] for name in runtimes}
    for _ in range(12):
        for name, runtime in runtimes.items():
            feed = dict(feeds[name])
            if step_model:
                feed["src_anchor_mask"] = np.ones(len(src.points_c), dtype=bool)
                feed["tgt_anchor_mask"] = np.ones(len(tgt.points_c), dtype=bool)
            start = time.perf_counter()
            runtime.networks.heads[step_model].run(None, feed)
            times[name].append(time.perf_counter() - start)
    a, b = (times[name] for name in runtimes)
    print(f"head {step_model}: " + ", ".join(f"{name} best {1e3 * min(t):.1f} ms, median {1e3 * np.median(t):.1f} ms"
                                             for name, t in times.items())
          + f"; ratio of medians {np.median(b) / np.median(a):.2f}")

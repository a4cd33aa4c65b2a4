"""Session 16: where two threads do and do not help. The encoding of both clouds (voxel grid,
pyramid, backbone; run at once with two threads) and the whole registration of 6 merged
3DMatch-size pairs of bench/latency.py, twice each, alternated between a one-thread runtime, a
two-thread one, and a two-thread one whose backbone session has one thread (so the two clouds'
backbones do not share one pool): medians in ms.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/two_threads.py [BUNDLE]
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, "bench")
from latency import merged_pairs  # noqa: E402

from amr.options import RegistrationOptions  # noqa: E402
from amr.runtime.onnx_networks import make_session  # noqa: E402
from amr.runtime.runtime import Runtime  # noqa: E402

bundle = Path(sys.argv[1] if len(sys.argv) > 1 else "models/indoor")
clouds = [(src, tgt) for _, src, tgt in merged_pairs(Path("data/benchmarks/synth-match/test"), 6)]
runtimes = {"1 thread": Runtime.load(bundle, threads=1), "2 threads": Runtime.load(bundle, threads=2),
            "2 threads, 1-thread backbone": Runtime.load(bundle, threads=2)}
runtimes["2 threads, 1-thread backbone"].networks.backbone = make_session(bundle / "backbone.onnx", 1)
for phase, call in (("encode both", lambda r, a, b: r.encode_pair(a, b, RegistrationOptions())),
                    ("register", lambda r, a, b: r.register(a, b))):
    times = {name: [] for name in runtimes}
    for _ in range(2):
        for a, b in clouds:
            for name, runtime in runtimes.items():
                start = time.perf_counter()
                call(runtime, a, b)
                times[name].append(time.perf_counter() - start)
    print(f"{phase}: " + ", ".join(f"{name} {1e3 * np.median(t):.0f} ms" for name, t in times.items()))

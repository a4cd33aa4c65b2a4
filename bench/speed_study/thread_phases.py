"""Session 17: wall time of the main thread's phases of a default registration (12 merged
3DMatch-size pairs), with one thread and with two.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/thread_phases.py models/indoor
"""
import collections
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, "bench")
from latency import merged_pairs  # noqa: E402

from amr.runtime import chain, hypotheses, onnx_networks  # noqa: E402
from amr.runtime.runtime import Runtime  # noqa: E402

wall: collections.Counter[str] = collections.Counter()


def timed(owner, name: str, label: str) -> None:
    function = getattr(owner, name)

    def wrapper(*args, **kwargs):
        if threading.current_thread() is not threading.main_thread():
            return function(*args, **kwargs)
        start = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            wall[label] += time.perf_counter() - start

    setattr(owner, name, wrapper)


timed(Runtime, "encode_pair", "encode both (codes and checks included)")
timed(onnx_networks.OnnxStepNetworks, "match", "head runs")
timed(chain, "local_to_global_registration", "LGR")
timed(chain, "step_anchors", "anchors")
timed(hypotheses, "_verify", "verification")
pairs = [(src, tgt) for _, src, tgt in merged_pairs(Path("data/benchmarks/synth-match/test"), 12)]
for threads in (1, 2):
    runtime = Runtime.load(sys.argv[1] if len(sys.argv) > 1 else "models/indoor", threads=threads)
    runtime.register(*pairs[0])
    wall.clear()
    start = time.perf_counter()
    for src, tgt in pairs:
        runtime.register(src, tgt)
    total = (time.perf_counter() - start) / len(pairs)
    print(f"{threads} thread(s): {1e3 * total:.0f} ms a pair; "
          + ", ".join(f"{label} {1e3 * value / len(pairs):.0f}" for label, value in wall.items()))

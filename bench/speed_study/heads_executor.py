"""Session 17: the head graphs of a two-thread runtime with 2 intra-op threads (the runtime's
setting) against onnxruntime's parallel executor (2 inter-op threads, 1 or 2 intra-op): default
registrations of 10 merged 3DMatch-size pairs, twice, the order alternated.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/heads_executor.py
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, "bench")
from latency import merged_pairs  # noqa: E402

from amr.runtime.onnx_networks import SessionSettings, make_session  # noqa: E402
from amr.runtime.runtime import Runtime  # noqa: E402

bundle = Path("models/indoor")
pairs = [(src, tgt) for _, src, tgt in merged_pairs(Path("data/benchmarks/synth-match/test"), 10)]
parallel = SessionSettings(execution_mode="parallel", inter_op_threads=2)
variants = {"2 intra-op (shipped)": (2, SessionSettings()), "1 intra-op, parallel": (1, parallel),
            "2 intra-op, parallel": (2, parallel)}
runtimes = {}
for name, (intra, settings) in variants.items():
    runtime = Runtime.load(bundle, threads=2)
    runtime.networks.heads = {model: make_session(bundle / spec.file, intra, settings)
                              for model, spec in zip(runtime.networks.heads, runtime.manifest.steps, strict=True)}
    runtimes[name] = runtime
times = {name: [] for name in runtimes}
for round_ in range(2):
    for i, (src, tgt) in enumerate(pairs):
        for name in list(runtimes) if (i + round_) % 2 == 0 else list(runtimes)[::-1]:
            start = time.perf_counter()
            runtimes[name].register(src, tgt)
            times[name].append(time.perf_counter() - start)
for name, values in times.items():
    print(f"{name}: median {1e3 * np.median(values):.0f} ms, mean {1e3 * np.mean(values):.0f} ms")

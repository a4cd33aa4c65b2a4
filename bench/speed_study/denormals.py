"""Session 18, issue 22: onnxruntime's `session.set_denormal_as_zero` on the two head graphs of
models/indoor, on one merged 3DMatch-size pair's feeds, alternated 12 times (median ms).

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/denormals.py
"""
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

sys.path.insert(0, "bench")
from latency import merged_pairs  # noqa: E402

from amr.options import RegistrationOptions  # noqa: E402
from amr.runtime.onnx_networks import cloud_feed, session_options  # noqa: E402
from amr.runtime.runtime import Runtime  # noqa: E402

runtime = Runtime.load("models/indoor")
[(_, src_points, tgt_points)] = merged_pairs(Path("data/benchmarks/synth-match/test"), 1, 3)
src, tgt, _ = runtime.encode_pair(src_points, tgt_points, RegistrationOptions())
feed = {**cloud_feed("src", src, runtime.networks.structure_codes(src)),
        **cloud_feed("tgt", tgt, runtime.networks.structure_codes(tgt))}


def session(path: Path, denormal_as_zero: bool) -> ort.InferenceSession:
    options = session_options(1)
    if denormal_as_zero:
        options.add_session_config_entry("session.set_denormal_as_zero", "1")
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


for name in ("step_0.onnx", "step_1.onnx"):
    inputs = dict(feed, src_anchor_mask=np.ones(len(src.points_c), bool), tgt_anchor_mask=np.ones(len(tgt.points_c), bool))
    sessions = {flag: session(Path("models/indoor") / name, flag) for flag in (False, True)}
    names = {i.name for i in sessions[False].get_inputs()}
    inputs = {k: v for k, v in inputs.items() if k in names}
    times = {flag: [] for flag in sessions}
    for _ in range(12):
        for flag, s in sessions.items():
            start = time.perf_counter()
            s.run(None, inputs)
            times[flag].append(time.perf_counter() - start)
    print(name, ", ".join(f"denormal_as_zero={flag}: {1e3 * np.median(t):.1f} ms" for flag, t in times.items()))

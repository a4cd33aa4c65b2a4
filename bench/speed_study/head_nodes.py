"""The heaviest nodes of each head graph (onnxruntime's profiler) over the default registration of
4 merged 3DMatch-size pairs: where a head's kernel time goes.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/head_nodes.py [OUT_DIR]
"""
import collections
import json
import sys
from pathlib import Path

sys.path.insert(0, "bench")
import stage_profile  # noqa: E402
from latency import merged_pairs  # noqa: E402

from amr.options import RegistrationOptions  # noqa: E402
from amr.runtime import onnx_networks  # noqa: E402

prefix = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/speed_study/ort_profile")
prefix.mkdir(parents=True, exist_ok=True)
onnx_networks.make_session = stage_profile.profiling_session_factory(prefix)
from amr.runtime.runtime import Runtime  # noqa: E402  (after the patch: its sessions profile)

runtime = Runtime.load("models/indoor")
for _, src, tgt in merged_pairs(Path("data/benchmarks/synth-match/test"), 4):
    runtime.register(src, tgt, RegistrationOptions(voxel_size=0.025))
for step_model, session in runtime.networks.heads.items():
    events = json.loads(Path(session.end_profiling()).read_text())
    runs = sum(1 for e in events if e.get("cat") == "Session" and e["name"] == "model_run")
    kernel_ms, shapes = collections.defaultdict(float), {}
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            node = e["name"][: -len("_kernel_time")]
            kernel_ms[(node, e["args"].get("op_name"))] += e["dur"] / 1000
            shapes[node] = e["args"].get("output_type_shape")
    total = sum(kernel_ms.values())
    print(f"head {step_model}: {runs} runs, kernel {total / runs:.1f} ms a run")
    for (node, op), ms in sorted(kernel_ms.items(), key=lambda item: -item[1])[:12]:
        print(f"  {ms / runs:6.2f} ms {100 * ms / total:4.1f}% {op:<12} {node[-60:]} {str(shapes[node])[:50]}")

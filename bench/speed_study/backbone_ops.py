"""Session 17: onnxruntime's kernel time of a backbone graph by op type, and its heaviest nodes,
over the merged sources of 3 synth-match test pairs, run twice (with the runtime's allocator settings).

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/backbone_ops.py models/indoor/backbone.onnx
"""
import collections
import json
import sys
from pathlib import Path

import onnxruntime as ort

sys.path.insert(0, "bench")
from latency import merged_pairs  # noqa: E402

from amr.geometry import prepare_cloud  # noqa: E402
from amr.geometry.frames import ScaledFrame  # noqa: E402
from amr.runtime import allocator  # noqa: E402
from amr.runtime.bundle import load_manifest  # noqa: E402
from amr.runtime.onnx_networks import backbone_feed  # noqa: E402

allocator.keep_freed_memory()
manifest = load_manifest(Path("models/indoor"))
feeds = [backbone_feed(prepare_cloud(ScaledFrame(src.mean(axis=0), 1.0).to_model(src), manifest.preprocess),
                       manifest.backbone.inputs)
         for _, src, _ in merged_pairs(Path("data/benchmarks/synth-match/test"), 3)]
options = ort.SessionOptions()
options.intra_op_num_threads = 1
options.enable_profiling = True
options.profile_file_prefix = "/tmp/backbone_ops"
session = ort.InferenceSession(sys.argv[1], options, providers=["CPUExecutionProvider"])
runs = 2 * len(feeds)
for _ in range(2):
    for feed in feeds:
        session.run(None, feed)
events = json.loads(Path(session.end_profiling()).read_text())
by_op, by_node, shapes = collections.defaultdict(float), collections.defaultdict(float), {}
for event in events:
    if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
        node, op = event["name"][: -len("_kernel_time")], event["args"].get("op_name")
        by_op[op] += event["dur"] / 1000
        by_node[(node, op)] += event["dur"] / 1000
        shapes[node] = event["args"].get("output_type_shape")
total = sum(by_op.values())
print(f"kernel {total / runs:.1f} ms a run")
for op, ms in sorted(by_op.items(), key=lambda item: -item[1])[:16]:
    print(f"  {op:<22} {ms / runs:6.2f} ms {100 * ms / total:5.1f}%")
for (node, op), ms in sorted(by_node.items(), key=lambda item: -item[1])[:16]:
    print(f"  {ms / runs:6.2f} ms {op:<12} {node[-50:]} {str(shapes[node])[:40]}")

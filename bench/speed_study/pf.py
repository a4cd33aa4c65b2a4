"""Minor page faults and time of a backbone run (a 4.5k-point cloud), with the malloc settings or not.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/pf.py default|malloc-env|arena
    (malloc-env: run it with MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=268435456)
"""
import resource
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from amr.geometry import prepare_cloud
from amr.geometry.frames import ScaledFrame
from amr.io.pairsets import load_cloud, load_pair_set
from amr.runtime.bundle import load_manifest
from amr.runtime.onnx_networks import backbone_feed

manifest = load_manifest(Path("models/indoor"))
pair_set = load_pair_set(Path("data/benchmarks/synth-match/test"))
# two fragments stacked (not aligned: only the size matters here)
points = np.concatenate([load_cloud(pair_set.pairs[0].source), load_cloud(pair_set.pairs[1].source)])
frame = ScaledFrame(points.mean(axis=0), 0.025 / manifest.reference_voxel)
feed = backbone_feed(prepare_cloud(frame.to_model(points), manifest.preprocess), manifest.backbone.inputs)
options = ort.SessionOptions()
options.intra_op_num_threads = options.inter_op_num_threads = 1
options.log_severity_level = 3
options.enable_cpu_mem_arena = sys.argv[1] == "arena"
session = ort.InferenceSession("models/indoor/backbone.onnx", options, providers=["CPUExecutionProvider"])
session.run(None, feed)
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
start = time.perf_counter()
for _ in range(6):
    session.run(None, feed)
seconds = (time.perf_counter() - start) / 6
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / 6
print(f"{sys.argv[1]}: {feed['points_0'].shape[0]} points; {seconds * 1e3:.1f} ms a run, {faults:.0f} minor faults a run")

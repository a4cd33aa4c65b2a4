"""Two backbone graphs timed alternately on 3 merged 3DMatch-size clouds; their outputs compared.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/bb_merged.py BEFORE/backbone.onnx AFTER/backbone.onnx
"""
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, "bench")
from latency import merged_fragment  # noqa: E402

from amr.geometry import prepare_cloud  # noqa: E402
from amr.geometry.frames import ScaledFrame  # noqa: E402
from amr.io.pairsets import load_pair_set  # noqa: E402
from amr.runtime.bundle import load_manifest  # noqa: E402
from amr.runtime.onnx_networks import backbone_feed, make_session  # noqa: E402

manifest = load_manifest(Path("models/indoor"))
pair_set = load_pair_set(Path("data/benchmarks/synth-match/test"))
fragments = json.loads((pair_set.root / "fragments.json").read_text())["fragments"]
feeds = []
for pair in pair_set.pairs[:3]:
    points = merged_fragment(pair_set.root, pair.source, pair.target, fragments, 0.025)
    frame = ScaledFrame(points.mean(axis=0), 1.0)
    feeds.append(backbone_feed(prepare_cloud(frame.to_model(points), manifest.preprocess), manifest.backbone.inputs))
print("points at the 5 cm input voxel", [feed["points_0"].shape[0] for feed in feeds])
sessions = {"before": make_session(Path(sys.argv[1]), 1), "after": make_session(Path(sys.argv[2]), 1)}
equal = all(np.array_equal(a, b) for feed in feeds
            for a, b in zip(sessions["before"].run(None, feed), sessions["after"].run(None, feed), strict=True))
print("outputs equal bit for bit:", equal)
times = {name: [] for name in sessions}
for round_ in range(3):
    for feed in feeds:
        for name in list(sessions) if round_ % 2 == 0 else list(sessions)[::-1]:
            start = time.perf_counter()
            sessions[name].run(None, feed)
            times[name].append(time.perf_counter() - start)
for name, values in times.items():
    print(f"{name} {np.mean(values) * 1e3:.1f} ms/run")
print(f"ratio after/before {sum(times['after']) / sum(times['before']):.3f}")

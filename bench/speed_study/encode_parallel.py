"""Session 17: what two Python threads give each per-cloud stage of an encoding, one-thread
sessions, the two clouds of 6 merged 3DMatch-size pairs at once against one after the other
(twice): the voxel grid, pyramid and patches; the backbone; the structure codes; verification's
inputs.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/encode_parallel.py
"""
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, "bench")
from latency import merged_pairs  # noqa: E402

from amr.geometry import prepare_cloud  # noqa: E402
from amr.geometry.frames import ScaledFrame  # noqa: E402
from amr.geometry.structure import structure_codes  # noqa: E402
from amr.runtime.runtime import Runtime  # noqa: E402
from amr.runtime.verification import prepare_cloud_checks  # noqa: E402

runtime = Runtime.load("models/indoor", threads=1)
pairs = [(src, tgt) for _, src, tgt in merged_pairs(Path("data/benchmarks/synth-match/test"), 6)]


def prepare(points):
    return prepare_cloud(ScaledFrame(points.mean(axis=0), 1.0).to_model(points), runtime.manifest.preprocess)


def checks(cloud):
    cloud.cache.clear()
    prepare_cloud_checks(cloud, True)


totals = {stage: [0.0, 0.0] for stage in ("voxel grid, pyramid, patches", "backbone", "structure codes",
                                          "verification inputs")}
with ThreadPoolExecutor(2) as pool:
    for _ in range(2):
        for clouds in pairs:
            prepared = [prepare(points) for points in clouds]
            encoded = [runtime.encode(points, 0.025, validated=True) for points in clouds]
            calls = {"voxel grid, pyramid, patches": (prepare, clouds), "backbone": (runtime.networks.encode, prepared),
                     "structure codes": (lambda c: structure_codes(c.points_c, runtime.manifest.structure), encoded),
                     "verification inputs": (checks, encoded)}
            for stage, (call, items) in calls.items():
                start = time.perf_counter()
                for item in items:
                    call(item)
                middle = time.perf_counter()
                list(pool.map(call, items))
                totals[stage][0] += middle - start
                totals[stage][1] += time.perf_counter() - middle
clouds_timed = 2 * 2 * len(pairs)
for stage, (serial, threaded) in totals.items():
    print(f"{stage}: one after the other {1e3 * serial / clouds_timed:.1f} ms a cloud, two at once "
          f"{1e3 * threaded / clouds_timed:.1f} ms a cloud ({threaded / serial:.2f}x)")

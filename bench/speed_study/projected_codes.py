"""Session 16: the structure codes of merged 3DMatch-size validation clouds, exact (65 a pair of
superpoints) against projected onto the shipped bundle's basis, alternated in one process: time
per cloud and how far the projected codes are from the exact ones times the basis.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/projected_codes.py [BUNDLE] [CLOUDS]
"""
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, "bench")
from latency import merged_pairs  # noqa: E402

from amr.geometry.structure import structure_codes  # noqa: E402
from amr.options import RegistrationOptions  # noqa: E402
from amr.runtime.runtime import Runtime  # noqa: E402

bundle = Path(sys.argv[1] if len(sys.argv) > 1 else "models/indoor")
num_clouds = int(sys.argv[2]) if len(sys.argv) > 2 else 8
runtime = Runtime.load(bundle)
projected_config = runtime.manifest.structure
exact_config = projected_config.without_basis()
basis = np.asarray(projected_config.code_basis, dtype=np.float64)
ratios = []
print(f"{'superpoints':>11} {'exact ms':>9} {'projected ms':>12} {'ratio':>6} {'max |error|':>11} {'relative':>9}")
for _, src_points, tgt_points in merged_pairs(Path("data/benchmarks/synth-match/val"), (num_clouds + 1) // 2):
    src, tgt, _ = runtime.encode_pair(src_points, tgt_points, RegistrationOptions())
    for cloud in (src, tgt):
        times = {"exact": [], "projected": []}
        for _ in range(3):
            for name, config in (("exact", exact_config), ("projected", projected_config)):
                start = time.perf_counter()
                codes = structure_codes(cloud.points_c, config)
                times[name].append(time.perf_counter() - start)
                if name == "exact":
                    expected = codes.astype(np.float64) @ basis
                else:
                    projected = codes
        exact_ms, projected_ms = (1e3 * min(times[k]) for k in ("exact", "projected"))
        error = np.abs(projected - expected)
        centred = expected - expected.mean(axis=(0, 1))
        ratios.append(projected_ms / exact_ms)
        print(f"{len(cloud.points_c):11d} {exact_ms:9.1f} {projected_ms:12.1f} {projected_ms / exact_ms:6.2f} "
              f"{error.max():11.2e} {np.linalg.norm(projected - expected) / np.linalg.norm(centred):9.2e}")
print(f"median ratio {statistics.median(ratios):.2f} over {len(ratios)} clouds")

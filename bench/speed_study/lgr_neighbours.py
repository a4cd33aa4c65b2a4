"""Session 16: two numpy stages before and after, on a merged 3DMatch-size cloud of
bench/latency.py (the runtime's encoding, default options): the LGR's inlier masks of 256
hypotheses over the cloud's own points under a noisy copy (moving every point under every
hypothesis against the expanded product of amr.geometry.lgr) and the pyramid's upsampling search
(all neighbour slots against the nearest only). Best of 7 each.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/lgr_neighbours.py
"""
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, "bench")
from latency import merged_pairs  # noqa: E402

from amr.geometry.kabsch import weighted_kabsch_batch  # noqa: E402
from amr.geometry.lgr import inlier_masks  # noqa: E402
from amr.geometry.neighbors import radius_neighbors  # noqa: E402
from amr.geometry.pyramid import stage_points  # noqa: E402
from amr.options import RegistrationOptions  # noqa: E402
from amr.runtime.runtime import Runtime  # noqa: E402


def best_ms(function, repeats: int = 7) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1e3 * min(times)


def moved_masks(transforms, src, tgt, radius):
    """The masks as session 15 computed them: every point moved under every hypothesis."""
    moved = np.matmul(src[None], np.swapaxes(transforms[:, :3, :3], 1, 2)) + transforms[:, None, :3, 3]
    offsets = moved - tgt[None]
    return np.einsum("hci,hci->hc", offsets, offsets) < radius * radius


runtime = Runtime.load("models/indoor")
[(_, src_points, tgt_points)] = merged_pairs(Path("data/benchmarks/synth-match/test"), 1)
src_cloud, _, _ = runtime.encode_pair(src_points, tgt_points, RegistrationOptions())
rng = np.random.default_rng(0)
src = src_cloud.points_f.astype(np.float64)
tgt = src + rng.normal(0.0, 0.05, src.shape)
groups = rng.integers(0, len(src), (256, 12))
hypotheses = weighted_kabsch_batch(src[groups], tgt[groups], np.ones((256, 12)))
assert np.array_equal(moved_masks(hypotheses, src, tgt, 0.1), inlier_masks(hypotheses, src, tgt, 0.1))


def chunked(masks):
    return lambda: [masks(hypotheses[i : i + 64], src, tgt, 0.1) for i in range(0, 256, 64)]


before, after = best_ms(chunked(moved_masks)), best_ms(chunked(inlier_masks))
print(f"inlier masks, 256 hypotheses x {len(src)} correspondences: {before:.1f} ms -> {after:.1f} ms "
      f"({after / before:.2f}x), the same masks")

config = runtime.manifest.preprocess.pyramid_config()
stages = stage_points(src_cloud.pyramid.points[0], config)
trees = [cKDTree(stage.astype(np.float64)) for stage in stages]
def upsampling(stage: int, slots: int):
    radius = 2.0 * config.stage_radius(stage)
    return lambda: radius_neighbors(stages[stage], stages[stage + 1], radius, slots, support_tree=trees[stage + 1])


for i in range(len(stages) - 1):
    limit = config.neighbor_limits[i + 1]
    full, nearest = best_ms(upsampling(i, limit)), best_ms(upsampling(i, 1))
    same = np.array_equal(upsampling(i, limit)()[:, 0], upsampling(i, 1)()[:, 0])
    print(f"upsampling {i} ({len(stages[i])} points): {limit} slots {full:.1f} ms, nearest only {nearest:.1f} ms; "
          f"column 0 {'the same' if same else 'DIFFERENT'}")

"""Session 17: verification's normals and LGR's Kabsch, stage by stage, on the merged sources and
targets of 3 synth-match test pairs: the share of fine points whose 10 nearest the pyramid's radius
table already holds (and whether they equal a fresh search), numpy's eigh against the closed form
of amr.geometry.normals (time and agreement with a float64 eigh), and Kabsch's covariance as a
three-operand einsum against one batched product.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/normals_kabsch.py
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, "bench")
from latency import merged_pairs  # noqa: E402

from amr.geometry.normals import smallest_eigenvectors  # noqa: E402
from amr.runtime.runtime import Runtime  # noqa: E402


def best_ms(function, *args, rounds: int = 5) -> float:
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        function(*args)
        times.append(time.perf_counter() - start)
    return 1e3 * min(times)


def misalignment(a: np.ndarray, b: np.ndarray) -> float:
    return float(1 - np.abs(np.einsum("ni,ni->n", a.astype(np.float64), b.astype(np.float64))).min())


runtime = Runtime.load("models/indoor")
for _, *clouds in merged_pairs(Path("data/benchmarks/synth-match/test"), 3):
    for points in clouds:
        cloud = runtime.encode(points, 0.025, validated=True)
        fine = cloud.points_f
        _, nearest = cloud.tree.query(fine, k=10)
        table = next(t for p, t in zip(cloud.pyramid.points, cloud.pyramid.neighbors, strict=True) if p is fine)
        full = table[:, 9] < len(fine)
        same = bool(np.array_equal(table[full, :10], nearest[full]))
        gathered = fine[nearest]
        local = gathered - gathered.mean(axis=1, keepdims=True)
        covariances = np.einsum("nki,nkj->nij", local, local)
        reference = np.linalg.eigh(covariances.astype(np.float64))[1][:, :, 0]
        eigh_ms = best_ms(np.linalg.eigh, covariances)
        closed_ms = best_ms(smallest_eigenvectors, covariances)
        print(f"{len(fine)} fine points: {full.mean():.1%} with 10 in the radius (equal to a fresh search: {same}); "
              f"eigh {eigh_ms:.2f} ms, closed form {closed_ms:.2f} ms; largest 1 - |cos| against float64 eigh: "
              f"eigh {misalignment(reference, np.linalg.eigh(covariances)[1][:, :, 0]):.1e}, "
              f"closed form {misalignment(reference, smallest_eigenvectors(covariances)):.1e}")
rng = np.random.default_rng(0)
for batches, count in ((256, 40), (1, 4000)):
    src, weights = rng.random((batches, count, 3)), rng.random((batches, count))
    tgt = src + 0.01 * rng.random((batches, count, 3))
    einsum_ms = best_ms(np.einsum, "bn,bni,bnj->bij", weights, src, tgt, rounds=50)
    product_ms = best_ms(lambda w, p, q: np.matmul(np.swapaxes(w[:, :, None] * p, 1, 2), q), weights, src, tgt,
                         rounds=50)
    difference = np.abs(np.einsum("bn,bni,bnj->bij", weights, src, tgt)
                        - np.matmul(np.swapaxes(weights[:, :, None] * src, 1, 2), tgt)).max()
    print(f"Kabsch covariances, {batches} x {count}: einsum {einsum_ms:.3f} ms, batched product {product_ms:.3f} ms "
          f"({product_ms / einsum_ms:.2f}x), largest difference {difference:.1e}")

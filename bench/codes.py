"""Time of the structure-embedding codes per cloud: numpy (the runtime's) against a codes.onnx graph
of an older bundle (format 2), side by side in one run, on the superpoints of real clouds.

    git show 6527f1f:models/indoor/codes.onnx > /tmp/codes_s3.onnx
    OMP_NUM_THREADS=1 .venv/bin/python bench/codes.py --pairs data/benchmarks/synth-match/test \\
        --onnx /tmp/codes_s3.onnx [--num-pairs 5] [--bundle models/indoor]

Each cloud is prepared as the runtime prepares it (the bundle's preprocessing at the 2.5 cm
reference); the ONNX graph is fed 64 rows at a time, as the format-2 runtime did. Prints the
median time per cloud of both, their ratio, and the largest difference of the codes.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from amr.geometry import prepare_cloud
from amr.geometry.structure import structure_codes
from amr.io.pairsets import load_pair_set
from amr.runtime.bundle import load_manifest


def onnx_codes(session: ort.InferenceSession, points_c: np.ndarray, chunk_rows: int = 64) -> np.ndarray:
    """(M, M, c) codes from a format-2 codes.onnx, row chunks into one array."""
    points_c = np.ascontiguousarray(points_c, dtype=np.float32)
    parts = [session.run(["codes"], {"points_c": points_c,
                                     "row_indices": np.arange(start, min(start + chunk_rows, len(points_c)))})[0]
             for start in range(0, len(points_c), chunk_rows)]
    return np.concatenate(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=Path, required=True)
    parser.add_argument("--onnx", type=Path, required=True, help="codes.onnx of a format-2 bundle")
    parser.add_argument("--bundle", type=Path, default=Path("models/indoor"))
    parser.add_argument("--num-pairs", type=int, default=5)
    args = parser.parse_args()

    manifest = load_manifest(args.bundle)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.enable_cpu_mem_arena = False
    session = ort.InferenceSession(str(args.onnx), sess_options=options, providers=["CPUExecutionProvider"])
    times: dict[str, list[float]] = {"numpy": [], "onnx": []}
    sizes, worst = [], 0.0
    for pair in load_pair_set(args.pairs).pairs[: args.num_pairs]:
        for points in (pair.load_source(), pair.load_target()):
            points_c = prepare_cloud(points - points.mean(axis=0), manifest.preprocess).points_c
            sizes.append(len(points_c))
            start = time.perf_counter()
            ours = structure_codes(points_c, manifest.structure)
            times["numpy"].append(time.perf_counter() - start)
            start = time.perf_counter()
            theirs = onnx_codes(session, points_c)
            times["onnx"].append(time.perf_counter() - start)
            worst = max(worst, float(np.abs(ours - theirs).max()))
    numpy_s, onnx_s = (statistics.median(times[k]) for k in ("numpy", "onnx"))
    print(f"{len(sizes)} clouds, {int(np.median(sizes))} superpoints (median; {min(sizes)}-{max(sizes)})")
    print(f"numpy {numpy_s * 1000:.1f} ms, codes.onnx {onnx_s * 1000:.1f} ms per cloud (median): "
          f"numpy takes {numpy_s / onnx_s:.2f}x the graph's time; largest |difference| {worst:.2e}")


if __name__ == "__main__":
    main()

"""Transforms of the default registration on a few pairs, saved, or compared with a saved run:
the check that a speed change leaves the results as they were (bit for bit, or within a bound).

    OMP_NUM_THREADS=1 .venv/bin/python bench/compare_transforms.py --pairs data/benchmarks/synth-lomatch/test \\
        --num-pairs 30 --out runs/speed/before.json          # on the code before the change
    OMP_NUM_THREADS=1 .venv/bin/python bench/compare_transforms.py --pairs data/benchmarks/synth-lomatch/test \\
        --num-pairs 30 --out runs/speed/after.json --compare runs/speed/before.json

Each pair is registered with default options (the hypothesis search included), as `amr eval
--method amr-onnx-5` does; the comparison prints the largest absolute difference of the (4, 4)
transforms (data units), of the confidences, and the pairs that differ at all.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from amr.io.pairsets import load_cloud, load_pair_set
from amr.options import RegistrationOptions
from amr.runtime.runtime import Runtime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=Path, required=True)
    parser.add_argument("--bundle", type=Path, default=Path("models/indoor"))
    parser.add_argument("--num-pairs", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--compare", type=Path, help="a saved run to compare with")
    args = parser.parse_args()

    runtime = Runtime.load(args.bundle, threads=args.threads)
    pair_set = load_pair_set(args.pairs)
    records = []
    for pair in pair_set.pairs[: args.num_pairs]:
        result = runtime.register(load_cloud(pair.source), load_cloud(pair.target), RegistrationOptions())
        records.append({"id": pair.id, "transform": result.transform.tolist(), "confidence": result.confidence,
                        "steps": len(result.chain.steps) - 1,
                        "tried": None if result.search is None else result.search.summary()["tried"],
                        "total_s": result.timings.get("total_s")})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(records, indent=1))
    print(f"{len(records)} pairs, {sum(r['total_s'] for r in records):.1f} s in all -> {args.out}")
    if args.compare:
        before = {r["id"]: r for r in json.loads(args.compare.read_text())}
        common = [r for r in records if r["id"] in before]
        transform_diff = [float(np.abs(np.array(r["transform"]) - np.array(before[r["id"]]["transform"])).max())
                          for r in common]
        confidence_diff = [abs((r["confidence"] or 0.0) - (before[r["id"]]["confidence"] or 0.0)) for r in common]
        differing = [r["id"] for r, d in zip(common, transform_diff, strict=True) if d > 0]
        print(f"compared {len(common)} pairs: largest transform difference {max(transform_diff):.3g}, "
              f"largest confidence difference {max(confidence_diff):.3g}, pairs with any difference: "
              f"{len(differing)} {differing[:10]}")


if __name__ == "__main__":
    main()

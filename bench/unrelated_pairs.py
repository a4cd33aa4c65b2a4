"""A pair set of scans of different places: sweeps from different sequences of a KITTI folder,
with a ground truth no estimate can meet (a 1e6 translation: no transform aligns them), so that
`amr eval` labels every answer wrong and counts how many a model calls registered.

    python bench/unrelated_pairs.py data/benchmarks/synth-kitti/val runs/unrelated_val --pairs 40
    amr eval --method amr-onnx-2 --option bundle=models/outdoor --pairs runs/unrelated_val --out X.json

An eval run of such a set on validation sequences is a `fit --returned` input for the flag (the
negatives that 10 m KITTI pairs, nearly all right, do not give); on test sequences it measures
the flag's false-registered rate.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

UNREACHABLE = 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", type=Path, help="a KITTI odometry folder (ROOT/sequences/NN/velodyne)")
    parser.add_argument("out", type=Path, help="folder for pairs.json")
    parser.add_argument("--pairs", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    sequences = sorted(p for p in (args.root / "sequences").iterdir() if (p / "velodyne").is_dir())
    if len(sequences) < 2:
        raise SystemExit("need two sequences or more")
    rng = np.random.default_rng(args.seed)
    truth = np.eye(4)
    truth[:3, 3] = UNREACHABLE
    pairs = []
    for n in range(args.pairs):
        a, b = rng.choice(len(sequences), 2, replace=False)
        scans = [sorted((sequences[s] / "velodyne").glob("*.bin")) for s in (a, b)]
        src, tgt = (scans[k][rng.integers(len(scans[k]))].resolve() for k in (0, 1))
        pairs.append({"id": f"unrelated_{n:03d}", "source": str(src), "target": str(tgt),
                      "T_target_source": truth.tolist(), "overlap": 0.0,
                      "note": f"sequence {sequences[a].name} against {sequences[b].name}: no overlap"})
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "pairs.json").write_text(json.dumps({"pairs": pairs}, indent=1) + "\n")
    print(f"{len(pairs)} unrelated pairs -> {args.out / 'pairs.json'}")


if __name__ == "__main__":
    main()

"""Validation: what the chain's steps after the first move, and how the result would differ had it
stopped after its first step (the first chain alone, hypotheses=1).

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/steps_study.py BUNDLE 100 data/benchmarks/synth-match/val > OUT.jsonl
    .venv/bin/python bench/speed_study/steps_study.py --summary OUT.jsonl

BUNDLE: one at the tolerance to study (session 15 ran the 0.25 deg one: `bench/set_stop_tolerance.py
--rotation-deg 0.25 --translation 0.01` on models/indoor).
"""
import json
import sys
from pathlib import Path

import numpy as np


def summary(path: str) -> None:
    rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    steps = [len(r["steps"]) - 1 for r in rows]
    print(f"{len(rows)} pairs; pairs by steps run (0, 1, ...): {np.bincount(steps).tolist()}, mean {np.mean(steps):.2f}")
    first = [r["steps"][1]["rmse"] < 0.2 for r in rows if len(r["steps"]) > 1]
    final = [r["steps"][-1]["rmse"] < 0.2 for r in rows]
    print(f"RMSE < 0.2 m: after the first step {sum(first)}, after the last {sum(final)}")
    longer = [r["steps"][-1]["rmse"] - r["steps"][1]["rmse"] for r in rows if len(r["steps"]) > 2]
    if longer:
        print("last minus first step's RMSE, 10th / 50th / 90th percentile (m):",
              np.percentile(longer, [10, 50, 90]).round(4).tolist())


def study(bundle: str, pairs: int, sets: list[str]) -> None:
    from amr.geometry.metrics import registration_rmse
    from amr.io.pairsets import load_pair_set
    from amr.options import RegistrationOptions
    from amr.runtime.runtime import Runtime

    runtime = Runtime.load(bundle)
    for set_path in sets:
        for pair in load_pair_set(Path(set_path)).pairs[:pairs]:
            src, tgt = pair.load_source(), pair.load_target()
            result = runtime.register(src, tgt, RegistrationOptions(hypotheses=1))
            steps = [{"step": s.step, "rot": s.moved_rotation_deg, "tr": s.moved_translation,
                      "rmse": registration_rmse(src, s.transform, pair.T_target_source)} for s in result.chain.steps]
            print(json.dumps({"set": set_path, "id": pair.id, "steps": steps}), flush=True)


if __name__ == "__main__":
    if sys.argv[1] == "--summary":
        summary(sys.argv[2])
    else:
        study(sys.argv[1], int(sys.argv[2]), sys.argv[3:])

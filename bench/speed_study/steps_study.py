"""Validation: what the chain's steps after the first move, and how the result would differ had it stopped
earlier (the first chain alone, hypotheses=1).

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/steps_study.py 100 data/benchmarks/synth-match/val > OUT.jsonl
"""
import json
import sys
from pathlib import Path

from amr.geometry.metrics import registration_rmse
from amr.io.pairsets import load_pair_set
from amr.options import RegistrationOptions
from amr.runtime.runtime import Runtime

rt = Runtime.load('models/indoor')
out = []
for set_path in sys.argv[2:]:
    ps = load_pair_set(Path(set_path))
    for pair in ps.pairs[: int(sys.argv[1])]:
        src, tgt = pair.load_source(), pair.load_target()
        res = rt.register(src, tgt, RegistrationOptions(hypotheses=1))
        gt = pair.T_target_source
        steps = [{"step": s.step, "rot": s.moved_rotation_deg, "tr": s.moved_translation,
                  "rmse": registration_rmse(src, s.transform, gt)} for s in res.chain.steps]
        out.append({"set": set_path, "id": pair.id, "steps": steps})
        print(json.dumps(out[-1]), flush=True)

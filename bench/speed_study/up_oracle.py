"""Validation only: how far the returned answers turn the true up direction (the fragments'
poses in their scenes, z up): the best case of an up-agreement feature for `registered`.

    python bench/speed_study/up_oracle.py [OUT.json]

Replays session 13 and 14's validation records (runs/s13/verif_*_val_*.jsonl,
runs/s14/alt_val_*.jsonl) with the shipped calibration.
"""
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

from amr.geometry import relative_rotation_error  # noqa: E402
from amr.io.pairsets import load_pair_set  # noqa: E402
from amr.runtime.verification import Calibration  # noqa: E402

calibration = Calibration.load(Path("models/indoor/calibration.json"))
paths = sorted(map(str, Path("runs/s13").glob("verif_*_val_*.jsonl"))) + sorted(map(str, Path("runs/s14").glob("alt_val_*.jsonl")))
records = fv._records(paths)
_, returned = fv.replay(records, calibration, *fv.search_policy(calibration))
poses, pairs = {}, {}
rows = []
for record, chosen in zip(records, returned, strict=True):
    root = Path(record["set"])
    if root not in poses:
        poses[root] = json.loads((root / "fragments.json").read_text())["fragments"]
        pairs.update({(root, pair.id): pair for pair in load_pair_set(root).pairs})
    pair = pairs[(root, record["id"])]
    up = np.array(poses[root][str(Path(pair.target).relative_to(root))]["pose_in_scene"])[:3, :3].T @ [0.0, 0.0, 1.0]
    estimate, truth = np.array(chosen["transform"]), np.asarray(pair.T_target_source)
    error = estimate[:3, :3] @ truth[:3, :3].T  # the estimate's rotation error, in the target's frame
    up_error = float(np.degrees(np.arccos(np.clip((error @ up) @ up, -1.0, 1.0))))
    confidence, _ = calibration.registered(chosen["features"])
    rows.append({"id": record["id"], "right": bool(chosen["label"]), "confidence": float(confidence),
                 "up_error_deg": up_error, "rre_deg": float(relative_rotation_error(estimate, truth))})
Path(sys.argv[1] if len(sys.argv) > 1 else "up_oracle.json").write_text(json.dumps(rows))
wrong = [r for r in rows if not r["right"]]
print(f"{len(rows)} returned, {len(wrong)} wrong")
for low, high in ((0, 10), (10, 30), (30, 90), (90, 181)):
    print(f"wrong with up error {low}-{high} deg: {sum(low <= r['up_error_deg'] < high for r in wrong)}")
median, p95 = np.percentile([r["up_error_deg"] for r in rows if r["right"]], [50, 95])
print(f"right answers' up error median {median:.2f} deg, 95th percentile {p95:.2f}")
for level in (0.5, 0.8):
    confident = [r for r in wrong if r["confidence"] >= level]
    print(f"wrong at confidence >= {level}: {len(confident)}, of them turning up by > 10 deg:"
          f" {sum(r['up_error_deg'] > 10 for r in confident)}; their rotation errors"
          f" {sorted(round(r['rre_deg']) for r in confident)}")

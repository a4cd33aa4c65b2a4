"""Screen-level: do the base's LGR runners-up (distinct hypotheses) hold right priors the 12 rotations' best miss?
   python runs/s14/runners.py OUT.jsonl PART/PARTS"""
import json
import sys
import time

sys.path.insert(0, "bench")
from pathlib import Path

import numpy as np
from fit_verification import VOXEL, candidate_label

from amr.geometry import grid_subsample
from amr.geometry.frames import transform_to_data_units
from amr.geometry.lgr import _group_by_patch, count_inliers, refine_transform, weighted_kabsch_batch
from amr.geometry.transforms import rotation_error_deg
from amr.io.pairsets import load_pair_set
from amr.runtime.chain import register_step, rotate_encoded_cloud
from amr.runtime.hypotheses import rotation_hypotheses
from amr.runtime.runtime import Runtime


def distinct_top(corr, cfg, k, deg=10.0, metres=0.5):
    grouped = _group_by_patch(corr, cfg.min_correspondences)
    if grouped is None:
        return []
    hyps = weighted_kabsch_batch(*grouped)
    counts = np.concatenate([count_inliers(hyps[i:i + 64], corr.src_points, corr.tgt_points, cfg.acceptance_radius)
                             for i in range(0, len(hyps), 64)])
    out = []
    for i in np.argsort(-counts, kind="stable"):
        t = refine_transform(hyps[i], corr, cfg)
        if all(rotation_error_deg(t[:3, :3], o[:3, :3]) > deg or np.linalg.norm(t[:3, 3] - o[:3, 3]) > metres for o, _ in out):
            n = int(count_inliers(t[None], corr.src_points, corr.tgt_points, cfg.acceptance_radius)[0])
            out.append((t, n))
        if len(out) == k:
            break
    return out

out_path, part = sys.argv[1], sys.argv[2]
k, parts = (int(x) for x in part.split("/"))
rt = Runtime.load("models/indoor")
cfg = rt.manifest.chain
FIRST, LAST = (int(x) for x in (sys.argv[3] if len(sys.argv) > 3 else "0:12").split(":"))
rots = rotation_hypotheses(24)[:LAST]
sets = ["data/benchmarks/synth-lomatch/val", "data/synth/val_lo_extra"]
done = set()
if Path(out_path).is_file():
    done = {json.loads(line)["id"] for line in open(out_path)}
with open(out_path, "a") as f:
    for folder in sets:
        for i, pair in enumerate(load_pair_set(folder).pairs):
            if i % parts != k or pair.id in done:
                continue
            t0 = time.perf_counter()
            src_pts, tgt_pts = pair.load_source(), pair.load_target()
            sampled = grid_subsample(src_pts, VOXEL)
            src, tgt = rt.encode(src_pts, VOXEL, "source"), rt.encode(tgt_pts, VOXEL, "target")
            rows = []
            for r_i, rot in list(enumerate(rots))[FIRST:]:
                turned = src if r_i == 0 else rotate_encoded_cloud(rt.networks, src, rot, rt.manifest.preprocess.fine_stage)
                step = register_step(rt.networks, cfg, 0, turned, tgt, None)
                for rank, (t_model, n) in enumerate(distinct_top(step.correspondences, cfg.lgr, 4)):
                    # model units -> caller's frame: the frames' inverse of transform_to_model_units
                    t = transform_to_data_units(t_model, turned.frame, tgt.frame)
                    rmse, label = candidate_label(t, pair.T_target_source, sampled, "rmse", VOXEL)
                    rows.append({"rotation": r_i, "rank": rank, "inliers": n, "rmse": rmse, "transform": t.tolist()})
            rec = {"id": pair.id, "set": folder, "time_s": time.perf_counter() - t0, "rows": rows}
            f.write(json.dumps(rec) + "\n")
            f.flush()
            print(pair.id, len(rows), round(rec["time_s"], 1), flush=True)

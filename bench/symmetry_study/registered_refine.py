"""Session 22, issue 16: on validation scenes no flag was fitted on, about half of the wrong answers
the shipped flag with viewpoints registers are near misses (RRE 1-15 deg). Does a classical
refinement from the returned transform, at the run's voxel, make them right, and how many right
answers does it break? Every returned result some flag would judge at or above --min-confidence is
refined with each method; one JSON line a result (the shipped flags' confidences, right before and
after each method, the refinement's move), from which the thresholds can be set on refined labels.

    OMP_NUM_THREADS=1 .venv/bin/python bench/symmetry_study/registered_refine.py \\
        --runs runs/s22/val/val_lo_xl5_*.json --out runs/s22/registered_refine_val5.jsonl

Methods: "icp" and "gicp" are the runtime's `refine` (Open3D point-to-plane ICP at 1 voxel,
small_gicp VGICP); "plane" is small_gicp's point-to-plane ICP at Open3D's settings (1 voxel,
50 iterations), which a runtime without Open3D could run.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

from amr.evaluation.runner import DEFAULT_FAMILIES, score_estimate  # noqa: E402
from amr.geometry import grid_subsample, relative_rotation_error  # noqa: E402
from amr.runtime.runtime import refine_transform  # noqa: E402
from amr.runtime.verification import Calibration  # noqa: E402

METHODS = ("icp", "gicp", "plane")


def plane_icp(src: np.ndarray, tgt: np.ndarray, init: np.ndarray, voxel: float) -> np.ndarray:
    import small_gicp

    result = small_gicp.align(np.asarray(tgt, np.float64), np.asarray(src, np.float64), init_T_target_source=init,
                              registration_type="PLANE_ICP", downsampling_resolution=voxel,
                              max_correspondence_distance=voxel, num_threads=1, max_iterations=50)
    return np.array(result.T_target_source, dtype=np.float64)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", nargs="+", required=True)
    parser.add_argument("--calibration", default="models/indoor/calibration.json")
    parser.add_argument("--min-confidence", type=float, default=0.6)
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    calibration = Calibration.load(Path(args.calibration))
    results = fv.returned_results(args.runs)
    figures, evidence, right, groups = fv._search_rows(args.runs)
    confidences = []
    for judged, judged_confidences in fv.search_flag_confidences(calibration, figures, evidence):
        confidence = np.full(len(right), np.nan)
        confidence[judged] = judged_confidences
        confidences.append(confidence)
    with_views, without = confidences
    chosen = np.flatnonzero(np.fmax(with_views, without) >= args.min_confidence)
    print(f"{len(results)} results, {len(chosen)} at confidence >= {args.min_confidence}", flush=True)
    fs = fv.FreeSpace(None)
    out = Path(args.out)
    done = {json.loads(line)["key"] for line in out.read_text().splitlines()} if out.exists() else set()
    with out.open("a") as sink:
        for n, i in enumerate(chosen):
            run, row = results[i]
            key = f"{run['pairs']}|{row['id']}"
            if key in done:
                continue
            src, tgt = fs.clouds(run["pairs"], row["id"], run["options"].get("random_rotation_deg"),
                                 run["options"].get("seed", 0))
            truth = fs.pair_sets[run["pairs"]][row["id"]][1].T_target_source
            sampled = grid_subsample(src, 0.025)
            voxel = float(row["info"]["scale"]["voxel_size"])
            returned = np.asarray(row["transform"], dtype=np.float64)
            record = {"key": key, "group": groups[i], "right": bool(right[i]),
                      "with_views": None if np.isnan(with_views[i]) else float(with_views[i]),
                      "without": None if np.isnan(without[i]) else float(without[i]),
                      "rre_deg": float(row["rre_deg"])}
            for method in METHODS:
                start = time.perf_counter()
                if method == "plane":
                    transform = plane_icp(src, tgt, returned, voxel)
                else:
                    transform, _ = refine_transform(src, tgt, returned, method, voxel)
                elapsed = time.perf_counter() - start
                _, _, _, success = score_estimate(transform, truth, sampled, DEFAULT_FAMILIES)
                moved = float(relative_rotation_error(transform, returned))
                record[method] = {"right": bool(success["3dmatch_rmse"]),
                                  "rre_deg": float(relative_rotation_error(transform, truth)),
                                  "moved_deg": moved,
                                  "moved_m": float(np.linalg.norm(transform[:3, 3] - returned[:3, 3])),
                                  "time_s": elapsed}
            sink.write(json.dumps(record) + "\n")
            sink.flush()
            if n % 200 == 0:
                print(f"{n} of {len(chosen)}", flush=True)
    summarise([json.loads(line) for line in out.read_text().splitlines()])


def summarise(records: list[dict], thresholds=(0.753, 0.8, 0.85, 0.884, 0.9, 0.926)) -> None:
    """Per flag and threshold: the results it registers, the wrong ones, and what each method makes
    right and breaks among them, with the precision after it."""
    for flag in ("with_views", "without"):
        for threshold in thresholds:
            registered = [r for r in records if r[flag] is not None and r[flag] >= threshold]
            wrong = sum(not r["right"] for r in registered)
            line = (f"{flag} t={threshold}: registered {len(registered)}, wrong {wrong} "
                    f"({1 - wrong / max(len(registered), 1):.4f})")
            for method in METHODS:
                fixed = sum(not r["right"] and r[method]["right"] for r in registered)
                broken = sum(r["right"] and not r[method]["right"] for r in registered)
                after = 1 - (wrong - fixed + broken) / max(len(registered), 1)
                line += f" | {method}: fixed {fixed} broken {broken} -> {after:.4f}"
            print(line)
    registered = [r for r in records if r["with_views"] is not None and r["with_views"] >= thresholds[0]]
    for method in METHODS:
        kept = [r[method]["moved_deg"] for r in registered if r["right"] and r[method]["right"]]
        fixed = [r[method]["moved_deg"] for r in registered if not r["right"] and r[method]["right"]]
        broken = [r[method]["moved_deg"] for r in registered if r["right"] and not r[method]["right"]]
        print(f"{method}: median time {np.median([r[method]['time_s'] for r in records]):.3f} s; moved (deg), "
              f"registered with viewpoints at {thresholds[0]}: right kept right median {np.median(kept):.1f}, "
              f"99th percentile {np.percentile(kept, 99):.1f}; fixed {min(fixed, default=np.nan):.1f}-"
              f"{max(fixed, default=np.nan):.1f}; broken {min(broken, default=np.nan):.1f}-{max(broken, default=np.nan):.1f}")


if __name__ == "__main__":
    main()

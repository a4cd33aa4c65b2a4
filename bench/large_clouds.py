"""Large scans through the shipped runtime with default options: RR, time, scale strategy and
peak memory, one fresh process per pair.

    OMP_NUM_THREADS=1 .venv/bin/python bench/large_clouds.py --pairs data/benchmarks/synth-match/test \
        [--scenes 8] [--points 500000] [--bundle models/indoor]

Each pair is a floor of --blocks synthetic scenes (each several rooms) set side by side, 1 m
apart: the source is the union of the first ~60% of every scene's fragments, the target the union
of the last ~60% (so they share the middles), densified with jittered copies (2 mm) to --points
points a cloud; the source is then moved by a seeded random rigid transform. At 2.5 cm three
scenes have about twice the bundle's 1200 superpoints, which the runtime used to refuse.
Success: RMSE < 0.2 m under the truth (the 3DMatch criterion); the peak is the process's VmHWM.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from memory import peak_rss_mib  # noqa: E402  (bench/memory.py: the process's VmHWM)


def floor_pair(root: Path, scenes: list[str], fragments: dict, points: int, seed: int):
    from amr.geometry import apply, grid_subsample, invert, random_transform

    src_parts, tgt_parts, offset = [], [], 0.0
    for scene in scenes:
        frames = sorted((m["fragment"], k) for k, m in fragments.items() if m["scene"] == scene)
        cut = max(2, int(round(0.6 * len(frames))))
        clouds = {k: apply(np.array(fragments[k]["pose_in_scene"]), np.load(root / k)) for _, k in frames}
        low = min(c[:, 0].min() for c in clouds.values())
        shift = np.array([offset - low, 0.0, 0.0])
        src_parts += [clouds[k] + shift for _, k in frames[:cut]]
        tgt_parts += [clouds[k] + shift for _, k in frames[len(frames) - cut:]]
        offset += max(c[:, 0].max() for c in clouds.values()) - low + 1.0

    def dense(parts) -> np.ndarray:
        merged = grid_subsample(np.concatenate(parts), 0.01)
        rng = np.random.default_rng(seed)
        copies = int(np.ceil(points / len(merged)))
        cloud = np.repeat(merged, copies, axis=0)[:points]
        return cloud + rng.normal(scale=0.002, size=cloud.shape)

    src_world, tgt = dense(src_parts), dense(tgt_parts)
    truth = random_transform(np.random.default_rng(seed), 180.0, 2.0)
    return apply(invert(truth), src_world), tgt, truth


def run_child(args) -> dict:
    from amr.geometry import registration_rmse, relative_rotation_error
    from amr.io.pairsets import load_pair_set
    from amr.runtime.runtime import Runtime

    pair_set = load_pair_set(args.pairs)
    fragments = json.loads((pair_set.root / "fragments.json").read_text())
    fragments = fragments.get("fragments", fragments)
    src, tgt, truth = floor_pair(pair_set.root, args.child.split(","), fragments, args.points, args.seed)
    runtime = Runtime.load(args.bundle)
    start = time.perf_counter()
    result = runtime.register(src, tgt)
    seconds = time.perf_counter() - start
    sample = src[np.random.default_rng(0).choice(len(src), 20000, replace=False)]
    rmse = registration_rmse(sample, result.transform, truth)
    return {"scenes": args.child, "points": [len(src), len(tgt)], "strategy": result.scale.strategy,
            "voxel": result.scale.voxel_size, "superpoints": list(result.scale.superpoints),
            "rre_deg": float(relative_rotation_error(result.transform, truth)), "rmse": float(rmse),
            "success": bool(rmse < 0.2), "registered": result.registered, "seconds": seconds,
            "peak_mib": peak_rss_mib()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=Path, required=True, help="a synthetic pair set with fragments.json")
    parser.add_argument("--bundle", type=Path, default=Path("models/indoor"))
    parser.add_argument("--scenes", type=int, default=8, help="pairs (floors) to register")
    parser.add_argument("--blocks", type=int, default=3, help="scenes side by side in one floor")
    parser.add_argument("--points", type=int, default=500_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(run_child(args)))
        return
    fragments = json.loads((args.pairs / "fragments.json").read_text())
    fragments = fragments.get("fragments", fragments)
    names = sorted({m["scene"] for m in fragments.values()})
    floors = [",".join(names[(i * args.blocks + j) % len(names)] for j in range(args.blocks))
              for i in range(args.scenes)]
    rows = []
    for index, scene in enumerate(floors):
        out = subprocess.run([sys.executable, __file__, "--pairs", str(args.pairs), "--bundle", str(args.bundle),
                              "--points", str(args.points), "--seed", str(args.seed + index), "--child", scene],
                             capture_output=True, text=True)
        if out.returncode != 0:
            print(f"{scene}: failed (exit {out.returncode}): {out.stderr.strip()[-400:]}", flush=True)
            continue
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(json.dumps(row), flush=True)
    if rows:
        print(f"RR={np.mean([r['success'] for r in rows]):.3f} n={len(rows)} "
              f"median_s={np.median([r['seconds'] for r in rows]):.2f} "
              f"max_peak_mib={max(r['peak_mib'] for r in rows):.0f} "
              f"registered={sum(bool(r['registered']) for r in rows)} "
              f"registered_wrong={sum(bool(r['registered']) and not r['success'] for r in rows)}")


if __name__ == "__main__":
    main()

"""Time per pair of the registration methods, side by side in one run, on 3DMatch-size fragments.

    OMP_NUM_THREADS=1 .venv/bin/python bench/latency.py --pairs data/benchmarks/synth-match/test \\
        --bundle models/indoor [--checkpoint export/checkpoints/base/latest.pt] \\
        [--steps-dir export/checkpoints/steps] [--num-pairs 5] [--threads 1] \\
        [--methods amr-onnx-5,amr-onnx-5@2,amr-onnx-5=OLD_BUNDLE,amr-5,fpfh-ransac-icp:v0.05] \\
        [--profile [--ort-profile]]

3DMatch fragments hold about 20k points at 2.5 cm; synthetic fragments hold about 13k, so each
cloud here is a fragment merged with a neighbouring fragment of its scene (moved by their
poses) and sampled at 2.5 cm, which gives about 20k points. Every method runs on every pair before the next
pair, so a change in machine load hits all of them alike; the table gives medians and the ratio
to the first method, and for chains the mean number of steps run (they stop early once a step no
longer moves the estimate). Methods whose models are missing are skipped with the reason; `amr-onnx-K@T` runs the bundle
with T onnxruntime threads (both cores: T = 2), `amr-onnx-K[@T]=DIR` runs the bundle in DIR instead of
--bundle (an older bundle beside the new one, in the same run), and `amr-onnx-K:hN` tries at most N
hypotheses (`amr-onnx-5:h1` is the single chain of before the hypothesis search); a classical
method with `:vX` samples at a voxel of X metres instead of 2.5 cm, and `:KEY=VALUE` sets a field
of its ClassicalConfig (`fpfh-ransac-icp:v0.05:ransac_max_iterations=1000000:ransac_confidence=0.9999`).
--offset skips that many pairs first (to time pairs other than the first ones).

--profile then registers every pair once more with the default chain of --bundle (after one
warm-up registration) and prints where the time goes, stage by stage (bench/stage_profile.py):
the npy decode of an upload, validation, voxel grid, neighbours, patches, structure codes, the
backbone and each head graph, anchors, LGR, verification, refinement; --ort-profile adds
onnxruntime's own profile of the graphs (kernel time per part of each graph: transformer,
Sinkhorn, superpoint matching, KPConv stages) and splits the graph rows of the stage table by it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from amr.evaluation.methods import MethodOptions, build_method
from amr.geometry import apply, compose, grid_subsample, invert, registration_rmse
from amr.io.pairsets import load_pair_set


def merged_fragment(root: Path, path: Path, partner: Path, fragments: dict, voxel: float) -> np.ndarray:
    """The fragment at `path` (N, 3 metres, its own frame) with the nearest other fragment of its
    scene (by index, not the pair's partner) moved into its frame, sampled at `voxel`."""
    key, partner_key = str(Path(path).relative_to(root)), str(Path(partner).relative_to(root))
    meta = fragments[key]
    points = np.load(path)
    others = [k for k, m in fragments.items() if m["scene"] == meta["scene"] and k not in (key, partner_key)]
    if others:
        other = min(others, key=lambda k: abs(fragments[k]["fragment"] - meta["fragment"]))
        pose, other_pose = np.array(meta["pose_in_scene"]), np.array(fragments[other]["pose_in_scene"])
        points = np.concatenate([points, apply(compose(invert(pose), other_pose), np.load(root / other))])
    return grid_subsample(points.astype(np.float32), voxel).astype(np.float64)


def scene_fragments(pair_set) -> dict:
    """The pair set's fragments.json: each fragment's scene, index and pose in its scene."""
    data = json.loads((pair_set.root / "fragments.json").read_text())
    return data["fragments"] if isinstance(data, dict) and "fragments" in data else data


def merged_pair(pair_set, fragments: dict, pair) -> tuple[np.ndarray, np.ndarray]:
    """A pair's source and target, each merged with its scene's nearest other fragment at 2.5 cm."""
    return (merged_fragment(pair_set.root, pair.source, pair.target, fragments, 0.025),
            merged_fragment(pair_set.root, pair.target, pair.source, fragments, 0.025))


def merged_pairs(root: Path, count: int, offset: int = 0) -> list[tuple[object, np.ndarray, np.ndarray]]:
    """(pair, source, target) of the pairs offset .. offset + count of the pair set at root, merged."""
    pair_set = load_pair_set(Path(root))
    fragments = scene_fragments(pair_set)
    return [(pair, *merged_pair(pair_set, fragments, pair)) for pair in pair_set.pairs[offset : offset + count]]


def _classical_setting(text: str) -> tuple[str, object]:
    """KEY=VALUE of a classical method's spec, the value as an int, float or bool when it reads as one."""
    key, _, value = text.partition("=")
    for kind in (int, float):
        try:
            return key, kind(value)
        except ValueError:
            pass
    return key, {"true": True, "false": False}.get(value.lower(), value)


def profile_default_chain(bundle: Path, threads: int, clouds: list[tuple[np.ndarray, np.ndarray]],
                          ort_profile: bool, hypotheses: int | None = None) -> None:
    """The stage table of the default chain over clouds [(source (N, 3), target (M, 3)), ...] in
    metres, each uploaded as float32 npy (decoded in the timing), one registration per pair."""
    from stage_profile import (
        StageTimer,
        print_ort_tables,
        print_stage_table,
        profiled,
        profiling_session_factory,
    )

    import amr.runtime.onnx_networks as onnx_networks
    from amr.io.npy import decode_npy, encode_npy
    from amr.options import RegistrationOptions
    from amr.runtime.runtime import Runtime

    with tempfile.TemporaryDirectory() as profile_dir:
        make_session = onnx_networks.make_session
        if ort_profile:
            onnx_networks.make_session = profiling_session_factory(Path(profile_dir))
        try:
            runtime = Runtime.load(bundle, threads=threads)
        finally:
            onnx_networks.make_session = make_session
        options = RegistrationOptions(voxel_size=0.025, hypotheses=hypotheses)
        runtime.register(*clouds[0], options)  # warm-up: first runs allocate (in the ORT profile too)
        timer = StageTimer()
        total_s, searched = 0.0, 0
        for src, tgt in clouds:
            uploads = [encode_npy(points, np.float32) for points in (src, tgt)]
            start = time.perf_counter()
            with profiled(runtime, timer):
                decode = timer.wrap("read/decode (npy upload)", decode_npy)
                result = runtime.register(decode(uploads[0]), decode(uploads[1]), options)
            total_s += time.perf_counter() - start
            searched += result.search is not None and result.search.summary()["tried"] > 1
        print(f"\nstage profile: default chain of {bundle}, {threads} thread(s), {len(clouds)} pairs "
              f"({searched} searched past the first hypothesis), {total_s / len(clouds):.3f} s per pair")
        split = None
        if ort_profile:
            sessions = {"backbone graph": runtime.networks.backbone}
            sessions.update({f"head graph {k}" + (" (base)" if k == 0 else ""): session
                             for k, session in runtime.networks.heads.items()})
            print("\nonnxruntime profile (the warm-up registration included):")
            split = print_ort_tables({name: Path(session.end_profiling()) for name, session in sessions.items()})
            print()
        print_stage_table(timer, total_s, len(clouds), split)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=Path, required=True, help="a synthetic pair set (amr synth)")
    parser.add_argument("--bundle", type=Path, default=Path("models/indoor"))
    parser.add_argument("--checkpoint", type=Path, help="torch base checkpoint (default: the export default)")
    parser.add_argument("--steps-dir", type=Path, help="torch step models (default: the export default)")
    parser.add_argument("--num-pairs", type=int, default=5)
    parser.add_argument("--offset", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--methods", default="amr-onnx-5,amr-onnx-1,amr-onnx-0,amr-5,amr-base,fpfh-ransac-icp",
                        help="comma-separated; empty: only the profile")
    parser.add_argument("--profile", action="store_true", help="the stage table of the default chain")
    parser.add_argument("--ort-profile", action="store_true", help="with --profile: onnxruntime's profiler too")
    parser.add_argument("--profile-hypotheses", type=int, help="with --profile: at most this many hypotheses")
    args = parser.parse_args()

    pair_set = load_pair_set(args.pairs)
    fragments = scene_fragments(pair_set)
    torch_extra = {"threads": args.threads}
    if args.checkpoint:
        torch_extra["checkpoint"] = str(args.checkpoint)
    if args.steps_dir:
        torch_extra["steps_dir"] = str(args.steps_dir)
    methods = {}
    for spec in filter(None, args.methods.split(",")):
        # NAME@T runs an onnx method with T intra-op threads (its sessions' own setting; torch's
        # thread count is process-wide, so torch methods all use --threads)
        # amr-onnx-K[@T][:hN][=BUNDLE]; a classical NAME[:vX][:KEY=VALUE...] (ClassicalConfig fields)
        head, _, bundle = spec.partition("=") if spec.startswith("amr-onnx") else (spec, "", "")
        head, *modifiers = head.split(":")
        settings = dict(_classical_setting(m) for m in modifiers if "=" in m)
        modifiers = [m for m in modifiers if "=" not in m]
        hypotheses = next((m[1:] for m in modifiers if m.startswith("h")), "")
        voxel = next((float(m[1:]) for m in modifiers if m.startswith("v")), 0.025)
        name, _, threads = head.partition("@")
        if (threads or bundle) and not name.startswith("amr-onnx"):
            raise SystemExit(f"{spec}: only amr-onnx-K methods take a per-method thread count or bundle")
        threads = int(threads) if threads else args.threads
        extra = {"bundle": bundle or str(args.bundle), "threads": threads} if name.startswith("amr-onnx") else (
            dict(torch_extra) if name.startswith(("amr-", "peal-")) else {})
        if hypotheses:
            if not name.startswith("amr-onnx"):
                raise SystemExit(f"{spec}: only amr-onnx-K methods take a number of hypotheses")
            extra["hypotheses"] = int(hypotheses)
        if voxel != 0.025 and name.startswith(("amr-", "peal-")):
            raise SystemExit(f"{spec}: the learned methods see the 2.5 cm fragments at their own scale; :v is "
                             "for classical methods")
        if settings:
            if name.startswith(("amr-", "peal-")):
                raise SystemExit(f"{spec}: KEY=VALUE settings are for classical methods")
            extra.update(settings)
        try:
            methods[spec] = build_method(name, MethodOptions(voxel_size=voxel, extra=extra))
        except Exception as exc:  # a missing bundle or checkpoint skips the method, with the reason
            print(f"skipped {spec}: {exc}")
    times: dict[str, list[float]] = {name: [] for name in methods}
    rmse: dict[str, list[float]] = {name: [] for name in methods}
    steps: dict[str, list[int]] = {name: [] for name in methods}
    sizes, clouds = [], []
    for pair in pair_set.pairs[args.offset: args.offset + args.num_pairs]:
        src, tgt = merged_pair(pair_set, fragments, pair)
        sizes += [len(src), len(tgt)]
        clouds.append((src, tgt))
        for name, method in methods.items():
            start = time.perf_counter()
            result = method(src, tgt)
            times[name].append(time.perf_counter() - start)
            rmse[name].append(registration_rmse(src, result.transform, pair.T_target_source))
            if "steps_run" in result.info:  # chains stop early, so their time depends on it
                steps[name].append(result.info["steps_run"])
    print(f"{len(sizes) // 2} pairs, {int(np.median(sizes))} points per cloud at 2.5 cm (median; "
          f"{min(sizes)}-{max(sizes)}), {args.threads} thread(s)")
    if times:
        print_method_table(times, rmse, steps)
    if args.profile:
        profile_default_chain(args.bundle, args.threads, clouds, args.ort_profile, args.profile_hypotheses)


def print_method_table(times: dict[str, list[float]], rmse: dict[str, list[float]],
                       steps: dict[str, list[int]]) -> None:
    first = next(iter(times))
    width = max(18, *(len(name) for name in times))
    print(f"{'method':<{width}} {'median s':>9} {'mean s':>7} {'min s':>7} {'max s':>7} {'x ' + first:>16} "
          f"{'mean x':>7} {'RR (RMSE<0.2)':>14} {'steps':>6}")
    reference = statistics.median(times[first])
    reference_mean = statistics.mean(times[first])
    for name, values in times.items():
        median, mean = statistics.median(values), statistics.mean(values)
        success = np.mean(np.array(rmse[name]) < 0.2)
        mean_steps = f"{np.mean(steps[name]):.1f}" if steps[name] else "-"
        print(f"{name:<{width}} {median:>9.2f} {mean:>7.2f} {min(values):>7.2f} {max(values):>7.2f} "
              f"{median / reference:>16.2f} {mean / reference_mean:>7.2f} {success:>14.0%} {mean_steps:>6}")


if __name__ == "__main__":
    main()

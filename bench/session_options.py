"""onnxruntime session settings, IO binding and concurrent encoding, side by side in one run.

    OMP_NUM_THREADS=1 .venv/bin/python bench/session_options.py --pairs data/benchmarks/synth-match/test \\
        [--bundle models/indoor] [--num-pairs 8] [--rounds 2]

On the 3DMatch-size merged fragments of bench/latency.py, every variant runs the same work on
every pair, once untimed and then --rounds times in an order that rotates from round to round
(so machine load hits all alike): the
backbone on both clouds, then the base head and the step head twice under fixed anchors (those
of the base's estimate), which is what a 2-step chain runs through onnxruntime. Variants:

- session settings (`SessionSettings`): graph optimisation level, memory arena, memory pattern,
  parallel execution mode with 2 inter-op threads;
- IO binding: each cloud's head inputs bound once as OrtValues and reused by every run;
- the two clouds' preprocessing and backbone in two Python threads (sessions with 1 and 2
  intra-op threads), against one after the other.

Prints the median time per pair of each variant, its ratio to the default, and the largest
difference of its outputs from the default's (0 means bit for bit). Before every variant a
64 MB buffer is written, so no variant finds the clouds' arrays (the codes: 40 MB a cloud) in
the cache the previous one warmed: without it, whichever ran second looked 0.7-0.8x faster.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import onnxruntime as ort
from latency import merged_fragment

from amr.geometry import extract_patch_correspondences, local_to_global_registration
from amr.io.pairsets import load_pair_set
from amr.runtime.bundle import load_manifest
from amr.runtime.chain import encode_cloud, precompute_structure_codes, step_anchors
from amr.runtime.onnx_networks import OnnxStepNetworks, SessionSettings, cloud_feed

SETTINGS = {
    "default (all, no arena, mem pattern)": SessionSettings(),
    # the same settings in sessions used for nothing else (the default's also run the other groups)
    "default again, sessions of their own": SessionSettings(),
    "graph optimisation basic": SessionSettings(graph_optimization="basic"),
    "all without MatMulTransposeFusion": SessionSettings(disabled_optimizers=("MatMulTransposeFusion",)),
    "graph optimisation extended": SessionSettings(graph_optimization="extended"),
    "memory arena on": SessionSettings(cpu_mem_arena=True),
    "memory pattern off": SessionSettings(mem_pattern=False),
    "parallel execution, 2 inter-op threads": SessionSettings(execution_mode="parallel", inter_op_threads=2),
}


class BoundHeads:
    """The heads of `networks` run through IO binding, each cloud's inputs bound once."""

    def __init__(self, networks: OnnxStepNetworks) -> None:
        self.networks = networks
        self.bound: dict[tuple[int, str, int], dict[str, ort.OrtValue]] = {}

    def cloud_values(self, side: str, cloud, codes: np.ndarray) -> dict[str, ort.OrtValue]:
        key = (id(cloud), side, id(codes))
        if key not in self.bound:
            self.bound[key] = {name: ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(array))
                               for name, array in cloud_feed(side, cloud, codes).items()}
        return self.bound[key]

    def run(self, step_model: int, src, tgt, src_anchor_mask, tgt_anchor_mask) -> list[np.ndarray]:
        session = self.networks.heads[step_model]
        binding = session.io_binding()
        for side, cloud in (("src", src), ("tgt", tgt)):
            for name, value in self.cloud_values(side, cloud, self.networks.structure_codes(cloud)).items():
                binding.bind_ortvalue_input(name, value)
        if step_model > 0:
            binding.bind_cpu_input("src_anchor_mask", np.asarray(src_anchor_mask, dtype=bool))
            binding.bind_cpu_input("tgt_anchor_mask", np.asarray(tgt_anchor_mask, dtype=bool))
        for output in session.get_outputs():
            binding.bind_output(output.name)
        session.run_with_iobinding(binding)
        return binding.copy_outputs_to_cpu()


def plain_run(networks: OnnxStepNetworks, step_model: int, src, tgt, src_anchor_mask, tgt_anchor_mask):
    feed = {**cloud_feed("src", src, networks.structure_codes(src)), **cloud_feed("tgt", tgt, networks.structure_codes(tgt))}
    if step_model > 0:
        feed["src_anchor_mask"] = np.asarray(src_anchor_mask, dtype=bool)
        feed["tgt_anchor_mask"] = np.asarray(tgt_anchor_mask, dtype=bool)
    return networks.heads[step_model].run(None, feed)


def heads_work(run, src, tgt, anchors) -> list[np.ndarray]:
    """Base head, then step head 1 twice under `anchors`: the outputs of the last run."""
    run(0, src, tgt, None, None)
    run(1, src, tgt, *anchors)
    return run(1, src, tgt, *anchors)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=Path, required=True)
    parser.add_argument("--bundle", type=Path, default=Path("models/indoor"))
    parser.add_argument("--num-pairs", type=int, default=8)
    parser.add_argument("--offset", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=2, help="timed runs of every variant per pair")
    args = parser.parse_args()

    manifest = load_manifest(args.bundle)
    networks = {name: OnnxStepNetworks(args.bundle, manifest, 1, settings=settings) for name, settings in SETTINGS.items()}
    default = networks[next(iter(SETTINGS))]
    bound = BoundHeads(default)
    two_threads = OnnxStepNetworks(args.bundle, manifest, 2)
    pair_set = load_pair_set(args.pairs)
    fragments = json.loads((pair_set.root / "fragments.json").read_text())
    fragments = fragments.get("fragments", fragments)
    chain = manifest.chain

    times: dict[str, list[float]] = {}
    differences: dict[str, float] = {}

    cache_flush = np.zeros(64 << 20, dtype=np.uint8)

    def timed(name: str, work):
        cache_flush[:] += 1  # evict what the previous variant left in the caches
        start = time.perf_counter()
        value = work()
        times.setdefault(name, []).append(time.perf_counter() - start)
        return value

    for index, pair in enumerate(pair_set.pairs[args.offset: args.offset + args.num_pairs]):
        points = [merged_fragment(pair_set.root, a, b, fragments, 0.025) for a, b in
                  ((pair.source, pair.target), (pair.target, pair.source))]
        src, tgt = (encode_cloud(default, p, manifest.preprocess, manifest.reference_voxel)
                    for p in points)
        precompute_structure_codes((src, tgt), manifest.structure)
        bound.bound.clear()  # bound per cloud: a new pair's clouds may reuse the old ones' ids
        base = plain_run(default, 0, src, tgt, None, None)
        correspondences = extract_patch_correspondences(base[3], base[4].astype(np.float64), base[5].astype(np.float64),
                                                        base[6], base[7], chain.lgr)
        result = local_to_global_registration(correspondences, chain.lgr)
        anchors = step_anchors(chain, src, tgt, result.transform if result else np.eye(4))

        variants = build_variants(networks, bound, two_threads, manifest, src, tgt, anchors, points)
        # one untimed run of every variant first: a session's first run at new input shapes plans
        # its memory and is slower, and whichever variant ran first on a pair paid for it
        outputs = {name: work() for name, work in variants}
        for round_index in range(args.rounds):
            shift = (index * args.rounds + round_index) % len(variants)
            for name, work in variants[shift:] + variants[:shift]:
                timed(name, work)
        for group in _groups(list(outputs)):
            for name in group[1:]:
                difference = max((float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max())
                                  for a, b in zip(outputs[name], outputs[group[0]], strict=True) if np.size(a)), default=0.0)
                differences[name] = max(differences.get(name, 0.0), difference)
        print(f"pair {index}: {len(src.points_f)} + {len(tgt.points_f)} fine points, "
              f"{len(src.points_c)} + {len(tgt.points_c)} superpoints", flush=True)

    print(f"\n{args.num_pairs} pairs x {args.rounds} rounds, one thread per session unless stated")
    for group in _groups(list(times)):
        reference = statistics.median(times[group[0]])
        print(f"{'variant':<66} {'median s':>9} {'ratio':>6} {'max |difference|':>17}")
        for name in group:
            median = statistics.median(times[name])
            difference = differences.get(name)
            print(f"{name:<66} {median:>9.3f} {median / reference:>6.2f} "
                  f"{'-' if difference is None else f'{difference:.3g}':>17}")
        print()


def build_variants(networks: dict[str, OnnxStepNetworks], bound: BoundHeads, two_threads: OnnxStepNetworks,
                   manifest, src, tgt, anchors, points: list[np.ndarray]) -> list[tuple[str, object]]:
    """(name, work) of every variant on one pair; work() returns the arrays to compare."""
    default = next(iter(networks.values()))
    variants = [(f"{name}: backbone x2 + 3 heads", lambda n=n: settings_work(n, src, tgt, anchors))
                for name, n in networks.items()]
    variants.append(("plain run: 3 heads", lambda: heads_work(lambda *a: plain_run(default, *a), src, tgt, anchors)))
    variants.append(("IO binding of the per-cloud inputs: 3 heads", lambda: heads_work(bound.run, src, tgt, anchors)))
    for threads, nets in ((1, default), (2, two_threads)):
        variants.append((f"encode both, one after the other, {threads} intra-op thread(s)",
                         lambda nets=nets: [encode_cloud(nets, p, manifest.preprocess, manifest.reference_voxel).feats_f for p in points]))
        variants.append((f"encode both in 2 Python threads, {threads} intra-op thread(s)",
                         lambda nets=nets: _encode_concurrently(nets, points, manifest)))
    return variants


def _groups(names: list[str]) -> list[list[str]]:
    """The variants compared with each other, the reference first (the order of SETTINGS)."""
    order = {name: i for i, name in enumerate(names)}
    groups = [[n for n in names if n.endswith("backbone x2 + 3 heads")], [n for n in names if n.endswith(": 3 heads")],
              [n for n in names if n.startswith("encode both")]]
    first = {0: next(iter(SETTINGS)), 1: "plain run", 2: "encode both, one after the other, 1"}
    return [sorted(g, key=lambda n, i=i: (not n.startswith(first[i]), order[n])) for i, g in enumerate(groups)]


def settings_work(networks: OnnxStepNetworks, src, tgt, anchors) -> list[np.ndarray]:
    """The backbone on both clouds and heads_work: the backbone features and the last head outputs."""
    features = [array for cloud in (src, tgt) for array in
                networks.backbone.run(["feats_c", "feats_f"], _backbone_feed(networks, cloud))]
    return features + list(heads_work(lambda *a: plain_run(networks, *a), src, tgt, anchors))


def _backbone_feed(networks: OnnxStepNetworks, cloud) -> dict[str, np.ndarray]:
    from amr.geometry import PreparedCloud
    from amr.runtime.onnx_networks import backbone_feed

    return backbone_feed(PreparedCloud(cloud.pyramid, cloud.patches, 0), networks.backbone_inputs)


def _encode_concurrently(networks: OnnxStepNetworks, points: list[np.ndarray], manifest) -> list[np.ndarray]:
    with ThreadPoolExecutor(2) as pool:
        clouds = list(pool.map(lambda p: encode_cloud(networks, p, manifest.preprocess, manifest.reference_voxel), points))
    return [cloud.feats_f for cloud in clouds]


if __name__ == "__main__":
    main()

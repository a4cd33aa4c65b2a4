"""Two versions of the runtime side by side in one run: time per pair, pair by pair alternated.

    git archive HEAD~3 service | tar -x -C /tmp/before      # the code before a change
    OMP_NUM_THREADS=1 .venv/bin/python bench/ab_latency.py --pairs data/benchmarks/synth-match/test \\
        --num-pairs 20 --side before=/tmp/before:models/indoor --side after=.:models/indoor \\
        [--side after-h1=.:models/indoor:1]

Each --side is NAME=TREE:BUNDLE[:HYPOTHESES]: a worker process imports the package (`amr`) from
TREE/service (TREE a checkout or an extracted archive) and loads BUNDLE; every pair (the
3DMatch-size merged fragments of bench/latency.py, default options at the 2.5 cm voxel) goes to
every worker in turn, the order rotating from pair to pair, so machine load hits all sides alike. Prints the
median and mean time per pair of each side, its ratio to the first side, and the largest
difference between its transforms and the first side's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

WORKER = r"""
import json, sys, time
sys.path.insert(0, sys.argv[1])
sys.path.insert(1, sys.argv[2])
import numpy as np
from latency import merged_pair, scene_fragments
from amr.io.pairsets import load_pair_set
from amr.options import RegistrationOptions
from amr.runtime.runtime import Runtime
runtime = Runtime.load(sys.argv[3], threads=int(sys.argv[5]))
hypotheses = int(sys.argv[4]) or None
pair_set = load_pair_set(sys.argv[6])
fragments = scene_fragments(pair_set)
import amr
print(json.dumps({"ready": True, "amr": amr.__file__}), flush=True)
for line in sys.stdin:
    pair = pair_set.pairs[int(line)]
    src, tgt = merged_pair(pair_set, fragments, pair)
    start = time.perf_counter()
    result = runtime.register(src, tgt, RegistrationOptions(voxel_size=0.025, hypotheses=hypotheses))
    seconds = time.perf_counter() - start
    print(json.dumps({"s": seconds, "transform": result.transform.tolist(), "steps": len(result.chain.steps) - 1}),
          flush=True)
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=Path, required=True)
    parser.add_argument("--num-pairs", type=int, default=10)
    parser.add_argument("--offset", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--side", action="append", required=True, help="NAME=TREE:BUNDLE[:HYPOTHESES]")
    args = parser.parse_args()

    bench_dir = str(Path(__file__).resolve().parent)
    shims = tempfile.TemporaryDirectory()
    workers, trees = {}, {}
    for spec in args.side:
        name, _, rest = spec.partition("=")
        tree, bundle, *hypotheses = rest.split(":")
        # the package is `amr`, its sources are TREE/service: a directory with an `amr` link to them
        # puts the tree's code ahead of the installed (editable) package on the worker's path
        trees[name] = (Path(tree) / "service").resolve()
        shim = Path(shims.name) / name
        shim.mkdir()
        (shim / "amr").symlink_to(trees[name], target_is_directory=True)
        workers[name] = subprocess.Popen(
            [sys.executable, "-c", WORKER, str(shim), bench_dir, bundle,
             hypotheses[0] if hypotheses else "0", str(args.threads), str(args.pairs)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    for name, worker in workers.items():
        loaded = Path(json.loads(worker.stdout.readline())["amr"]).resolve()
        if loaded.parent != trees[name]:
            raise SystemExit(f"side {name}: imported amr from {loaded.parent}, not {trees[name]}")
    names = list(workers)
    times: dict[str, list[float]] = {name: [] for name in names}
    steps: dict[str, list[int]] = {name: [] for name in names}
    differences: dict[str, float] = {name: 0.0 for name in names}
    for turn, index in enumerate(range(args.offset, args.offset + args.num_pairs)):
        transforms = {}
        for name in names[turn % len(names):] + names[: turn % len(names)]:
            workers[name].stdin.write(f"{index}\n")
            workers[name].stdin.flush()
            record = json.loads(workers[name].stdout.readline())
            times[name].append(record["s"])
            steps[name].append(record["steps"])
            transforms[name] = np.array(record["transform"])
        for name in names[1:]:
            differences[name] = max(differences[name], float(np.abs(transforms[name] - transforms[names[0]]).max()))
    for worker in workers.values():
        worker.stdin.close()
        worker.wait()
    reference, reference_mean = statistics.median(times[names[0]]), statistics.mean(times[names[0]])
    print(f"{args.num_pairs} pairs from {args.offset} of {args.pairs}, {args.threads} thread(s)")
    print(f"{'side':<40} {'median s':>9} {'mean s':>7} {'x first':>8} {'mean x':>7} {'steps':>6} {'max |dT|':>9}")
    for name in names:
        median, mean = statistics.median(times[name]), statistics.mean(times[name])
        print(f"{name:<40} {median:>9.3f} {mean:>7.3f} {median / reference:>8.2f} {mean / reference_mean:>7.2f} "
              f"{np.mean(steps[name]):>6.2f} {differences[name]:>9.2g}")


if __name__ == "__main__":
    main()

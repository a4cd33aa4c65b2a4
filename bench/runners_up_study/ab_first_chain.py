"""What the runners-up cost a pair the first chain settles: the shipped search with and without
them (alternatives=2 / 0), alternated on each pair, best of 2 each (synth-match test pairs)."""
import statistics
import sys
import time

from amr.io.pairsets import load_pair_set
from amr.runtime.runtime import RegistrationOptions, Runtime

runtime = Runtime.load("models/indoor")
options = RegistrationOptions(voxel_size=0.025)
ratios = []
for pair in load_pair_set("data/benchmarks/synth-match/test").pairs[: int(sys.argv[1])]:
    src, tgt = pair.load_source(), pair.load_target()
    best = {0: float("inf"), 2: float("inf")}
    searched = False
    for alternatives in (0, 2, 2, 0):
        start = time.perf_counter()
        result = runtime.register(src, tgt, options, alternatives=alternatives)
        best[alternatives] = min(best[alternatives], time.perf_counter() - start)
        searched |= not result.search.stopped_early
    if not searched:  # the first chain settled it: only the runners-up of its base step differ
        ratios.append(best[2] / best[0])
        print(f"{pair.id}: {best[0]:.3f} s without, {best[2]:.3f} s with ({ratios[-1]:.3f}x)", flush=True)
print(f"{len(ratios)} settled pairs: median {statistics.median(ratios):.3f}x, mean {statistics.mean(ratios):.3f}x")

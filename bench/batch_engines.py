"""Pairs per second of `amr batch` on the local process pool against a dask.distributed
LocalCluster with the same number of workers, on one folder, side by side in one run (the two
engines alternate, each run with a fresh results file and encoding cache; times include the
engines' start-up):

    python bench/batch_engines.py DIR [--workers 2] [--pairs all] [--intrinsics FILE] [--hypotheses 1]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from amr.batch import DaskExecutor, run_batch  # noqa: E402
from amr.io import camera_from_argument  # noqa: E402
from amr.options import RegistrationOptions  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scans", type=Path)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--pairs", default="all")
    parser.add_argument("--intrinsics")
    parser.add_argument("--hypotheses", type=int)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    camera = camera_from_argument(args.intrinsics, None) if args.intrinsics else None
    options = RegistrationOptions(hypotheses=args.hypotheses)
    rates: dict[str, list[float]] = {"process pool": [], "dask LocalCluster": []}
    for round_ in range(args.rounds):
        for engine in rates:
            work = Path(tempfile.mkdtemp(prefix="engines-"))
            start = time.perf_counter()
            executor = DaskExecutor(f"local:{args.workers}") if engine.startswith("dask") else None
            try:
                summary = run_batch(args.scans, work / "results.jsonl", args.pairs, None, options,
                                    workers=args.workers, camera=camera, executor=executor)
            finally:
                if executor is not None:
                    executor.close()
            seconds = time.perf_counter() - start
            rates[engine].append(summary.done / seconds)
            shutil.rmtree(work)
            print(f"round {round_}: {engine}: {summary.done} pairs ({summary.failed} failed) in {seconds:.1f} s, "
                  f"{summary.done / seconds:.3f} pairs/s", flush=True)
    for engine, values in rates.items():
        print(f"{engine}: mean {sum(values) / len(values):.3f} pairs/s over {len(values)} runs")


if __name__ == "__main__":
    main()

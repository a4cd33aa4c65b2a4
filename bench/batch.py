"""Batch registration throughput: one folder of scans, `consecutive` then `all` pairs, one run.

    OMP_NUM_THREADS=1 .venv/bin/python bench/batch.py [--bundle models/indoor] [--workers N] [--scans 20]

The scans are the first 20 fragments of data/benchmarks/synth-match/test/fragments/ (sorted by
path), or, where that is absent, 20 crops of a structured room. Prints, per pair mode, the pairs
per second of the whole batch (encoding included) and the backbone runs, against the 2 x pairs a
pair-by-pair runner would need. Each mode gets its own results file and encoding cache, so both
start cold.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from amr.batch import PAIR_MODES, run_batch
from amr.geometry import apply, random_transform
from amr.runtime.bundle import DEFAULT_BUNDLE
from amr.runtime.runtime import RegistrationOptions

REPO_ROOT = Path(__file__).resolve().parents[1]
FRAGMENTS = REPO_ROOT / "data" / "benchmarks" / "synth-match" / "test" / "fragments"


def prepare_scans(folder: Path, fragments: Path, count: int) -> str:
    """Fills folder with `count` scans (links to fragment .npy files, or generated crops) whose
    names sort in the order taken; returns where they came from."""
    folder.mkdir(parents=True)
    found = sorted(fragments.glob("*/*.npy"))[:count] if fragments.is_dir() else []
    if len(found) == count:
        for index, fragment in enumerate(found):
            (folder / f"{index:02d}-{fragment.parent.name}-{fragment.name}").symlink_to(fragment.resolve())
        return f"{count} fragments of {fragments}"
    sys.path.insert(0, str(REPO_ROOT / "tests"))
    from conftest import structured_cloud  # the tests' scene generator, not a copy of it

    rng = np.random.default_rng(0)
    scene = structured_cloud(rng, 40000)  # a 3 m room in metres
    for index in range(count):
        # windows sliding along x, so consecutive scans overlap by most of their extent
        start = 1.5 * index / max(count - 1, 1)
        crop = scene[(scene[:, 0] >= start) & (scene[:, 0] < start + 1.5)]
        np.save(folder / f"{index:02d}-crop.npy", apply(random_transform(rng, 30, 0.5), crop))
    return f"{count} generated crops ({fragments} has fewer than {count} fragments)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLE, help="model bundle (default models/indoor)")
    parser.add_argument("--scans", type=int, default=20)
    parser.add_argument("--fragments", type=Path, default=FRAGMENTS)
    parser.add_argument("--workers", type=int, default=1, help="worker processes (1: in this process)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads per worker")
    parser.add_argument("--steps", type=int, help="refinement steps K (default: the bundle's)")
    args = parser.parse_args()

    options = RegistrationOptions(steps=args.steps)
    with tempfile.TemporaryDirectory(prefix="amr-bench-batch-") as work:
        work = Path(work)
        origin = prepare_scans(work / "scans", args.fragments, args.scans)
        print(f"bundle {args.bundle}, {origin}, workers {args.workers}, threads {args.threads}")
        for mode in PAIR_MODES:
            summary = run_batch(work / "scans", work / f"{mode}.jsonl", mode, args.bundle, options,
                                workers=args.workers, threads=args.threads)
            print(f"{mode:<12} pairs={summary.pairs:<4} pairs/s={summary.pairs_per_second:.2f} "
                  f"backbone_runs={summary.backbone_runs} (pair by pair: {2 * summary.pairs}) "
                  f"encode={summary.encode_seconds:.1f}s register={summary.register_seconds:.1f}s "
                  f"total={summary.seconds:.1f}s failed={summary.failed}")


if __name__ == "__main__":  # the process pool spawns workers that import this file
    main()

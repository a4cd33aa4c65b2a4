"""Command line of the generator: `amr synth ...` and `python -m amr.export.data.synth ...`.

    amr synth --out DIR --split train --pairs N --seed S [--min-overlap A --max-overlap B] [--workers W]
    amr synth --benchmark synth-match --split test --out data/benchmarks   # -> data/benchmarks/synth-match/test
    amr synth --benchmark all --out data/benchmarks                        # both benchmarks, test and val
"""

from __future__ import annotations

import argparse
import sys
import time


def _fraction(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"overlap is a fraction in [0, 1] (0.3 means 30 %), got {text}")
    return value


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def add_synth_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds the generator's options to parser (an `amr synth` subparser or a standalone one)."""
    parser.add_argument("--out", required=True, help="output folder (a benchmark goes to OUT/<name>/<split>)")
    parser.add_argument("--split", choices=("train", "val", "test"), default=None,
                        help="which scenes: the three splits never share a scene (default train; "
                             "with --benchmark: every split the benchmark has)")
    parser.add_argument("--pairs", type=_positive, default=100, help="number of pairs (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed within the split (default 0)")
    parser.add_argument("--min-overlap", type=_fraction, default=0.1, help="lowest overlap, fraction (default 0.1)")
    parser.add_argument("--max-overlap", type=_fraction, default=0.9, help="highest overlap, fraction (default 0.9)")
    parser.add_argument("--benchmark", default=None,
                        help="build a named benchmark with its fixed seed and size: synth-match, "
                             "synth-lomatch, synth-lomatch-xl (800 test pairs), or all (the first two; "
                             "ignores --pairs/--seed/--*-overlap)")
    parser.add_argument("--workers", type=_positive, default=1, help="processes, one scene each (default 1)")
    parser.add_argument("--threads", type=_positive, default=1, help="ray casting threads per process (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def run_synth(args: argparse.Namespace) -> int:
    """Runs the generator for parsed arguments; returns the exit status."""
    from .benchmarks import BENCHMARKS, build_benchmark
    from .generate import generate_pair_set

    progress = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    if args.benchmark is not None:
        if args.benchmark == "all":
            names = sorted(name for name, spec in BENCHMARKS.items() if spec.in_all)
        else:
            names = [args.benchmark]
        unknown = [n for n in names if n not in BENCHMARKS]
        if unknown:
            print(f"unknown benchmark {unknown[0]!r}; known: {', '.join(sorted(BENCHMARKS))}, all",
                  file=sys.stderr)
            return 2
        for name in names:
            splits = [args.split] if args.split else list(BENCHMARKS[name].pairs)  # every split it has
            for split in splits:
                if split not in BENCHMARKS[name].pairs:
                    print(f"benchmark {name} has no {split} split", file=sys.stderr)
                    return 2
                summary = build_benchmark(name, args.out, split, args.workers, args.threads, progress)
                print(f"{name} {split}: {summary.describe()}")
        return 0
    if args.min_overlap >= args.max_overlap:
        print(f"--min-overlap ({args.min_overlap}) must be below --max-overlap ({args.max_overlap})", file=sys.stderr)
        return 2
    start = time.perf_counter()
    summary = generate_pair_set(args.out, args.split or "train", args.pairs, args.seed, args.min_overlap,
                                args.max_overlap, workers=args.workers, threads=args.threads, progress=progress)
    print(summary.describe())
    if summary.pairs < summary.requested:
        print(f"warning: only {summary.pairs} of {summary.requested} pairs within the scene budget "
              f"({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["benchmark"]:  # `python -m amr.export.data.synth benchmark NAME ...` style
        if len(argv) < 2:
            print("usage: python -m amr.export.data.synth benchmark NAME|all --out DIR [--split test|val]",
                  file=sys.stderr)
            return 2
        argv = ["--benchmark", argv[1]] + argv[2:]
    parser = argparse.ArgumentParser(prog="python -m amr.export.data.synth",
                                     description="Synthetic indoor scan pairs in the pair-set format.")
    add_synth_arguments(parser)
    return run_synth(parser.parse_args(argv))

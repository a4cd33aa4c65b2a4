"""Command line of the generator: `amr synth ...` and `python -m amr.export.data.synth ...`.

    amr synth --out DIR --split train --pairs N --seed S [--min-overlap A --max-overlap B] [--workers W]
    amr synth --benchmark synth-match --split test --out data/benchmarks   # -> data/benchmarks/synth-match/test
    amr synth --benchmark all --out data/benchmarks                        # both benchmarks, test and val
    amr synth --domain outdoor --out DIR --split train --pairs N --seed S  # LiDAR sweeps, KITTI odometry layout
    amr synth --benchmark synth-kitti --out data/benchmarks                # -> data/benchmarks/synth-kitti/{val,test}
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
    parser.add_argument("--domain", choices=("indoor", "outdoor"), default=None,
                        help="indoor: Kinect fragments as 3DMatch, pairs.json (default); outdoor: 64-beam LiDAR "
                             "sweeps along streets in the KITTI odometry layout, KITTI pairs >= 10 m apart "
                             "(default with --benchmark: the benchmark's)")
    parser.add_argument("--split", choices=("train", "val", "test"), default=None,
                        help="which scenes: the three splits never share a scene (default train; "
                             "with --benchmark: every split the benchmark has)")
    parser.add_argument("--pairs", type=_positive, default=100, help="number of pairs (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed within the split (default 0)")
    parser.add_argument("--min-overlap", type=_fraction, default=0.1,
                        help="lowest overlap, fraction (default 0.1; indoor)")
    parser.add_argument("--max-overlap", type=_fraction, default=0.9,
                        help="highest overlap, fraction (default 0.9; indoor)")
    parser.add_argument("--benchmark", default=None,
                        help="build a named benchmark with its fixed seed and size: synth-match, "
                             "synth-lomatch, synth-lomatch-xl (800 test pairs), synth-kitti (outdoor), or all "
                             "(the first two; with --domain outdoor: synth-kitti; ignores --pairs/--seed/--*-overlap)")
    parser.add_argument("--workers", type=_positive, default=1, help="processes, one scene each (default 1)")
    parser.add_argument("--threads", type=_positive, default=1, help="ray casting threads per process (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    outdoor = parser.add_argument_group("outdoor only (--domain outdoor, not with --benchmark)")
    outdoor.add_argument("--h-res", type=float, default=None, metavar="DEG",
                         help="horizontal (azimuth) resolution of the LiDAR in degrees (default 0.2; coarser is faster)")
    outdoor.add_argument("--max-range", type=float, default=None, metavar="M",
                         help="range limit of the LiDAR in metres, 80-120 (default 100)")
    outdoor.add_argument("--length", type=float, default=None, metavar="M",
                         help="metres driven per sequence (default 450)")
    outdoor.add_argument("--pair-sweeps-only", action="store_true",
                         help="write only the sweeps of paired frames (about 1 in 6; poses for all frames): "
                              "smaller and faster training sets, read by amr eval the same")


def _outdoor_config(args: argparse.Namespace):
    """The OutdoorConfig of --h-res/--max-range/--length; raises ValueError on bad values."""
    from dataclasses import replace

    from .outdoor_config import OutdoorConfig

    config = OutdoorConfig()
    lidar, drive = config.lidar, config.drive
    if args.h_res is not None:
        if not 0.05 <= args.h_res <= 5.0:
            raise ValueError(f"--h-res is in degrees, 0.05-5, got {args.h_res}")
        lidar = replace(lidar, horizontal_resolution_deg=args.h_res)
    if args.max_range is not None:
        if not 80.0 <= args.max_range <= 120.0:
            raise ValueError(f"--max-range is 80-120 m (a 64-beam LiDAR's range), got {args.max_range}")
        lidar = replace(lidar, max_range=args.max_range)
    if args.length is not None:
        if args.length < 15.0:
            raise ValueError(f"--length must allow a pair 10 m apart: at least 15 m, got {args.length}")
        drive = replace(drive, length=args.length)
    return config.with_(lidar=lidar, drive=drive)


def _outdoor_options(args: argparse.Namespace) -> list[str]:
    return [flag for flag in ("--h-res", "--max-range", "--length", "--pair-sweeps-only")
            if getattr(args, flag[2:].replace("-", "_"), None) not in (None, False)]


def run_synth(args: argparse.Namespace) -> int:
    """Runs the generator for parsed arguments; returns the exit status."""
    from .benchmarks import BENCHMARKS, benchmark_dir, build_benchmark

    progress = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    domain = getattr(args, "domain", None)
    if args.benchmark is not None:
        if _outdoor_options(args):
            print(f"{_outdoor_options(args)[0]} does not apply to --benchmark (a benchmark has a fixed config)",
                  file=sys.stderr)
            return 2
        if args.benchmark == "all":
            names = sorted(name for name, spec in BENCHMARKS.items()
                           if spec.in_all and spec.domain == (domain or "indoor"))
        else:
            names = [args.benchmark]
        unknown = [n for n in names if n not in BENCHMARKS]
        if unknown:
            print(f"unknown benchmark {unknown[0]!r}; known: {', '.join(sorted(BENCHMARKS))}, all",
                  file=sys.stderr)
            return 2
        for name in names:
            if domain is not None and BENCHMARKS[name].domain != domain:
                print(f"benchmark {name} is {BENCHMARKS[name].domain}, not --domain {domain}", file=sys.stderr)
                return 2
            if BENCHMARKS[name].domain == "outdoor" and _refuse_outdoor_output(
                    [benchmark_dir(name, args.out, split) for split in ([args.split] if args.split else
                                                                        BENCHMARKS[name].pairs)]):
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
    if domain == "outdoor":
        return _run_outdoor(args, progress)
    if _outdoor_options(args):
        print(f"{_outdoor_options(args)[0]} is an outdoor option (--domain outdoor)", file=sys.stderr)
        return 2
    from .generate import generate_pair_set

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


def _refuse_outdoor_output(folders) -> bool:
    """Prints why and returns True if an outdoor output folder already holds sequences or poses."""
    from .outdoor import check_output_free

    try:
        for folder in folders:
            check_output_free(folder)
    except FileExistsError as exc:
        print(exc, file=sys.stderr)
        return True
    return False


def _run_outdoor(args: argparse.Namespace, progress) -> int:
    from .outdoor import generate_kitti_set

    try:
        config = _outdoor_config(args)
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return 2
    if _refuse_outdoor_output([args.out]):
        return 2
    summary = generate_kitti_set(args.out, args.split or "train", args.pairs, args.seed, config,
                                 workers=args.workers, threads=args.threads, progress=progress,
                                 pair_sweeps_only=args.pair_sweeps_only)
    print(summary.describe())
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
                                     description="Synthetic indoor scan pairs in the pair-set format, or outdoor "
                                                 "LiDAR sequences in the KITTI odometry layout.")
    add_synth_arguments(parser)
    return run_synth(parser.parse_args(argv))

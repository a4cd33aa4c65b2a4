"""The `amr` command line: one entry point, one subcommand per task.

Subcommands that need the torch training side (synth, train, export) import it
lazily, so the runtime commands work where only the service is installed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

# `amr eval --out` rewrites its report after this many pairs (and at the end)
EVAL_REPORT_EVERY = 25


def _add_eval(subparsers) -> None:
    p = subparsers.add_parser("eval", help="run a method on every pair of a pair set and print the table")
    p.add_argument("--method", required=True, help="method name (see `amr methods`)")
    p.add_argument("--pairs", required=True, type=Path,
                   help="pair set: a pairs.json folder, a 3DMatch-style folder or a KITTI odometry folder")
    p.add_argument("--out", type=Path, help="write the summary and per-pair rows as JSON here (rewritten every "
                   f"{EVAL_REPORT_EVERY} pairs with complete=false, so a long run that stops keeps its rows)")
    p.add_argument("--voxel-size", type=float,
                   help="voxel size in the data's units (default: the bundle's automatic scale for amr-onnx "
                        "methods, 0.025 = 3DMatch's 2.5 cm for the others and for scoring)")
    p.add_argument("--threshold-scale", type=float, default=1.0,
                   help="multiply the metric success thresholds (RMSE, RTE) by this, for data not in "
                        "metres at room scale (e.g. 0.08 for the 15 cm Stanford bunny)")
    p.add_argument("--primary", help="threshold family of the summary line (default: kitti for KITTI "
                                     "folders, else 3dmatch_rmse)")
    p.add_argument("--limit", type=int, help="only the first N pairs")
    p.add_argument("--part", metavar="K/N", help="only every N-th pair from the K-th (0-based), to split one "
                                                 "evaluation over N processes; the seeds stay those of the "
                                                 "whole set, so the parts add up to the whole run")
    p.add_argument("--random-rotation", type=float, metavar="DEG",
                   help="rotate each source by a seeded random rotation of up to DEG degrees first "
                        "(for pair sets whose scans start nearly aligned)")
    p.add_argument("--rotation-axis", choices=("any", "up"), default="any",
                   help="with --random-rotation: any axis (default), or up: a yaw about z (levelled sensors)")
    p.add_argument("--repeat", type=int, default=1, metavar="N",
                   help="evaluate each pair N times, each from its own seeded rotation (rows ID#r)")
    p.add_argument("--seed", type=int, default=0, help="seed for methods with randomness")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="method-specific option, repeatable (e.g. --option steps=5)")
    p.add_argument("--quiet", action="store_true", help="no per-pair progress lines")
    p.set_defaults(func=_run_eval)


def _parse_options(items: list[str]) -> dict:
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--option needs KEY=VALUE, got {item!r}")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def _run_eval(args) -> int:
    from .evaluation.methods import MethodOptions, build_method
    from .evaluation.report import format_table, summarise
    from .evaluation.runner import evaluate_pair_set
    from .geometry import DEFAULT_FAMILIES
    from .io import write_atomically
    from .io.pairsets import load_pair_set

    pair_set = load_pair_set(args.pairs)
    options = MethodOptions(voxel_size=args.voxel_size, seed=args.seed, extra=_parse_options(args.option))
    method = build_method(args.method, options)
    families = [family.scaled(args.threshold_scale) for family in DEFAULT_FAMILIES]
    primary = args.primary or ("kitti_rre5_rte2" if pair_set.kind == "kitti" else "3dmatch_rmse")
    pairs_to_run = pair_set.pairs[: args.limit]
    part = _parse_part(args.part) if args.part else None
    if part is not None:
        pairs_to_run = pairs_to_run[part[0]::part[1]]

    thresholds = {f.name: _describe(f) for f in families}
    family_names = [f.name for f in families]
    finished = []

    def write_report(rows, summary, complete: bool) -> None:
        # "complete" tells a partial report (a run that stopped) from a finished one
        report = {
            "method": args.method,
            "pairs": str(args.pairs),
            "complete": complete,
            "options": {"voxel_size": args.voxel_size, "seed": args.seed, "threshold_scale": args.threshold_scale,
                        "random_rotation_deg": args.random_rotation, "rotation_axis": args.rotation_axis,
                        "repeat": args.repeat, "extra": options.extra, "part": args.part},
            "thresholds": thresholds,
            "summary": summary.to_json(),
            "rows": [row.to_json() for row in rows],
        }
        write_atomically(args.out, json.dumps(report, indent=1).encode())

    def progress(row) -> None:
        finished.append(row)
        if args.out and len(finished) % EVAL_REPORT_EVERY == 0 and len(finished) < len(pairs_to_run) * args.repeat:
            write_report(finished, summarise(finished, family_names, primary), complete=False)
        if args.quiet:
            return
        status = "ok  " if row.success[primary] else ("ERR " if row.error else "fail")
        print(f"[{len(finished)}/{len(pairs_to_run) * args.repeat}] {status} {row.id}: RRE={row.rre_deg:.3g} deg "
              f"RTE={row.rte:.3g} time={row.time_s:.2f}s" + (f" {row.error}" if row.error else ""),
              file=sys.stderr, flush=True)

    rows = evaluate_pair_set(pair_set, method, options, families, args.limit, on_result=progress,
                             random_rotation_deg=args.random_rotation, part=part, rotation_axis=args.rotation_axis,
                             repeats=args.repeat)
    summary = summarise(rows, family_names, primary)
    title = (f"method {args.method} on {pair_set.name} ({pair_set.kind}, {len(rows)} pairs), "
             f"voxel {options.sampling_voxel:g}{'' if args.voxel_size else ' (default)'}, threshold scale {args.threshold_scale:g}"
             + (f", source {'turned about z' if args.rotation_axis == 'up' else 'rotated'} up to "
                f"{args.random_rotation:g} deg" if args.random_rotation else "")
             + (f", {args.repeat} starts a pair" if args.repeat > 1 else ""))
    if args.out:
        write_report(rows, summary, complete=True)
    print(format_table(summary, title, thresholds))
    return 0


def _parse_part(text: str) -> tuple[int, int]:
    from .errors import OptionsError

    k, sep, n = text.partition("/")
    if not (sep and k.isdigit() and n.isdigit() and 0 <= int(k) < int(n)):
        raise OptionsError(f"--part takes K/N with 0 <= K < N, got {text!r}")
    return int(k), int(n)


def _describe(family) -> str:
    parts = []
    if family.max_rmse is not None:
        parts.append(f"RMSE<{family.max_rmse:g}")
    if family.max_rre_deg is not None:
        parts.append(f"RRE<{family.max_rre_deg:g}deg")
    if family.max_rte is not None:
        parts.append(f"RTE<{family.max_rte:g}")
    return " ".join(parts)


def _add_methods(subparsers) -> None:
    p = subparsers.add_parser("methods", help="list the registration methods")
    p.set_defaults(func=_run_methods)


def _run_methods(args) -> int:
    from .evaluation.methods import available_methods

    for name, description in available_methods().items():
        print(f"{name:<22} {description}")
    return 0


def _add_runtime_options(p, noun: str, threads_help: str) -> None:
    """The options every command that runs the bundle takes (register, batch)."""
    which = p.add_mutually_exclusive_group()
    which.add_argument("--bundle", type=Path, help="model bundle folder (default: models/indoor, or $AMR_BUNDLE)")
    which.add_argument("--model", metavar="NAME",
                       help="the bundle of the model repository called NAME (the repository: $AMR_MODEL_REPOSITORY, "
                            "default the shipped models/ folder; the default model is indoor)")
    p.add_argument("--steps", type=int, help="refinement steps K (default: the bundle's; 0 = base estimate only)")
    units = p.add_mutually_exclusive_group()
    units.add_argument("--voxel-size", type=float,
                       help=f"the {noun}' equivalent of the model's reference voxel (indoor 2.5 cm, outdoor "
                            "0.5 m), in their units (default: automatic scale from the clouds' superpoint counts, "
                            "see the README)")
    units.add_argument("--unit-scale", type=float, help=f"metres per unit of the {noun} (0.001 for millimetres)")
    p.add_argument("--refine", choices=("icp", "gicp"), help="classical refinement after the chain")
    p.add_argument("--hypotheses", type=int, help="source rotations tried when the first result is not "
                                                  "confidently right (default: the bundle's; 1 = one chain)")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="registration options from a TOML or YAML file (the fields of RegistrationOptions: "
                        "steps, voxel_size or unit_scale, refine, hypotheses, and init for register); "
                        "flags given as well take precedence")
    p.add_argument("--threads", type=int, default=1, help=threads_help)
    _add_depth_options(p)


def _registration_options(args, init: np.ndarray | None = None):
    """The one RegistrationOptions of a register or batch command: --config, then the flags."""
    from .options import RegistrationOptions

    flags = {"steps": args.steps, "voxel_size": args.voxel_size, "unit_scale": args.unit_scale,
             "refine": args.refine, "hypotheses": args.hypotheses, "init": init}
    if args.config is not None:
        return RegistrationOptions.from_file(args.config, **flags)
    return RegistrationOptions(**{key: value for key, value in flags.items() if value is not None})


# What the readers accept, for the help of the commands that read clouds.
FORMATS_HELP = "PLY, PCD, XYZ/TXT/CSV, NPY, KITTI .bin, LAS/LAZ, E57 or a 16-bit depth PNG"


def _add_depth_options(p) -> None:
    """How depth images (.png) become points: one camera for every image the command reads."""
    p.add_argument("--intrinsics", metavar="FX,FY,CX,CY|FILE",
                   help="pinhole intrinsics of depth images in pixels: four numbers, or a text file holding them "
                        "or the 3x3 camera matrix (as 7-Scenes' camera-intrinsics.txt); needed for .png")
    p.add_argument("--depth-scale", metavar="UNITS_PER_METRE|NAME",
                   help="raw depth units per metre of depth images: a number, or tum (5000), 7scenes or "
                        "3dmatch (1000); default 1000 (millimetres)")


def _depth_camera(args):
    from .io import camera_from_argument

    return camera_from_argument(args.intrinsics, args.depth_scale)


def _add_register(subparsers) -> None:
    p = subparsers.add_parser("register", help="register a source cloud onto a target cloud")
    p.add_argument("source", type=Path, help=f"source cloud ({FORMATS_HELP})")
    p.add_argument("target", type=Path, help=f"target cloud ({FORMATS_HELP})")
    _add_runtime_options(p, "clouds", "onnxruntime threads (default 1)")
    p.add_argument("--init", type=Path, help="4x4 text file: initial transform (source into target) as X_0")
    p.add_argument("--method", help="use a registry method (`amr methods`) instead of the bundle, "
                                    "e.g. fpfh-ransac-icp")
    p.add_argument("--seed", type=int, default=0, help="seed for methods with randomness")
    p.add_argument("--gt", type=Path, help="optional 4x4 text file with the true transform, to print errors")
    p.add_argument("--out", type=Path, help="write the result JSON here (else stdout)")
    p.set_defaults(func=_run_register)


def _read_transform(path: Path) -> np.ndarray:
    from .errors import InputError

    try:
        values = np.loadtxt(path, dtype=np.float64).reshape(-1)
    except ValueError as exc:
        raise InputError(f"{path}: not a 4x4 transform of numbers ({exc})") from None
    if values.size != 16:
        raise InputError(f"{path}: expected 16 numbers (a 4x4 transform), found {values.size}")
    return values.reshape(4, 4)


def _run_register(args) -> int:
    import time

    from .geometry import relative_rotation_error, relative_translation_error
    from .io import read_point_cloud

    camera = _depth_camera(args)
    src, tgt = read_point_cloud(args.source, camera=camera), read_point_cloud(args.target, camera=camera)
    start = time.perf_counter()
    if args.method:
        from .evaluation.methods import MethodOptions, build_method

        method = build_method(args.method, MethodOptions(voxel_size=args.voxel_size or 0.025, seed=args.seed))
        result = method(src, tgt)
        transform, details = np.asarray(result.transform), {"method": args.method, "info": result.info}
    else:
        from .runtime.runtime import Runtime

        options = _registration_options(args, _read_transform(args.init) if args.init else None)
        runtime = Runtime.load(_bundle_dir(args), threads=args.threads)
        registration = runtime.register(src, tgt, options)
        transform, details = registration.transform, registration.to_dict()
        details.pop("transform")
    output = {
        "transform": transform.tolist(),
        "convention": "row-major 4x4, maps source points into the target frame: p_tgt = R @ p_src + t",
        "source": str(args.source), "target": str(args.target),
        "num_points": {"source": len(src), "target": len(tgt)},
        "time_s": time.perf_counter() - start,
        **details,
    }
    if args.gt:
        gt = _read_transform(args.gt)
        output["error_vs_gt"] = {"rre_deg": relative_rotation_error(transform, gt),
                                 "rte": relative_translation_error(transform, gt)}
    text = json.dumps(output, indent=1)
    if args.out:
        args.out.write_text(text)
        print(f"wrote {args.out}")
    else:
        print(text)
    return 0


def _add_batch(subparsers) -> None:
    p = subparsers.add_parser("batch", help="register the scans of a folder pair by pair, each scan encoded once")
    p.add_argument("scans", type=Path, help=f"folder of scans ({FORMATS_HELP}), in name order; a folder "
                                            "with depth PNGs: those alone (their pose or intrinsics texts are skipped)")
    p.add_argument("--out", type=Path,
                   help="(required unless --map) results, one JSON line per pair, appended as each completes; a rerun skips finished pairs. "
                        "Consecutive or all pairs also write the trajectory (scan 0 = world) beside it: "
                        "OUT_STEM.kitti.txt and OUT_STEM.tum.txt")
    p.add_argument("--pairs", default="consecutive",
                   help="consecutive (i, i+1; default), all (i < j), or a text file of `source target` scan "
                        "names, one pair per line")
    p.add_argument("--workers", type=int, help="worker processes (default: CPU count / --threads; 1 = in process)")
    _add_runtime_options(p, "scans", "onnxruntime threads per worker (default 1)")
    p.add_argument("--merged", type=Path, help="also write the scans merged in the first scan's frame, "
                                               "voxel-downsampled (consecutive pairs only)")
    p.add_argument("--map", type=Path, metavar="OUTDIR",
                   help="place every scan in one frame (the first scan's): register each scan with the next "
                        "--window ones (every pair in a folder of at most 12) and with its --loops most similar "
                        "scans, optimise the pose graph (open3d, line process: inconsistent edges are pruned) "
                        "and write OUTDIR/poses.json (world_from_scan 4x4 per scan, null when unconnected), "
                        "trajectory.kitti.txt, trajectory.tum.txt, edges.jsonl (every edge and whether it was "
                        "kept), map.ply and summary.json; pairs.jsonl there makes a rerun resume")
    p.add_argument("--scheduler", metavar="local[:N]|ADDRESS",
                   help="run the encoding and registration tasks on a dask.distributed cluster: local:N "
                        "(N worker processes here) or a scheduler address (`dask scheduler` on one machine, "
                        "`dask worker ADDRESS` on each; scans, bundle and output at the same paths on all); "
                        "this process alone writes the results, so a rerun resumes as usual")
    p.add_argument("--window", type=int, default=3, help="with --map: the next scans each scan is registered with")
    p.add_argument("--loops", type=int, default=2, help="with --map: loop-closure candidates per scan")
    p.add_argument("--retry-errors", action="store_true", help="run the pairs the results file records as errors again")
    p.add_argument("--report", type=Path, metavar="PATH.html",
                   help="also write one self-contained HTML page (no network, no other file: mail it or open it "
                        "offline): the placed scans drawn top-down (the chained consecutive pairs, or the --map "
                        "poses), the pairs' table and their confidence")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=_run_batch)


def _bundle_dir(args) -> Path | None:
    if getattr(args, "model", None):
        from .runtime.repository import bundle_named

        repository = os.environ.get("AMR_MODEL_REPOSITORY")
        return bundle_named(args.model, Path(repository) if repository else None)  # BundleError: unknown name
    return args.bundle or (Path(os.environ["AMR_BUNDLE"]) if os.environ.get("AMR_BUNDLE") else None)


def _run_batch(args) -> int:
    options = _registration_options(args)
    workers = args.workers or max(1, (os.cpu_count() or 1) // max(args.threads, 1))
    executor = None
    if args.scheduler is not None:
        from .batch import DaskExecutor

        executor = DaskExecutor(args.scheduler)
    try:
        return _batch_with(args, options, workers, executor)
    finally:
        if executor is not None:
            executor.close()


def _batch_with(args, options, workers: int, executor) -> int:
    from .batch import run_batch
    from .runtime.bundle import BundleError

    if args.report is not None:
        from .batch.report import check_report_path

        check_report_path(args.report)  # before the batch runs
    if args.map is not None:
        from .batch.map import run_map

        if args.out is not None or args.merged is not None or args.pairs != "consecutive":
            raise SystemExit("amr batch: --map plans its own pairs and writes its own files: "
                             "leave out --out, --pairs and --merged")
        summary = run_map(args.scans, args.map, _bundle_dir(args), options, workers=workers, threads=args.threads,
                          window=args.window, loop_candidates=args.loops, quiet=args.quiet,
                          camera=_depth_camera(args), retry_errors=args.retry_errors, executor=executor)
        if args.report is not None:
            from .batch.report import report_map

            summary.outputs["report"] = str(report_map(args.report, args.scans, args.map, summary.to_dict(),
                                                       _bundle_dir(args), _depth_camera(args)))
        print(json.dumps(summary.to_dict(), indent=1))
        return 0
    if args.out is None:
        raise SystemExit("amr batch: give --out (the results file) or --map (a map folder)")
    try:
        summary = run_batch(args.scans, args.out, args.pairs, _bundle_dir(args), options, workers=workers,
                            threads=args.threads, merged=args.merged, quiet=args.quiet,
                            retry_errors=args.retry_errors, camera=_depth_camera(args), executor=executor)
    except BundleError as exc:
        print(f"amr batch: error: {exc}", file=sys.stderr)
        return 2
    output = summary.to_dict()
    if args.report is not None:
        from .batch.report import report_batch

        output["report"] = str(report_batch(args.report, args.scans, args.out, output, _bundle_dir(args),
                                            _depth_camera(args)))
    print(json.dumps(output, indent=1))
    return 1 if summary.failed else 0


def _add_serve(subparsers) -> None:
    p = subparsers.add_parser("serve", help="run the HTTP API (settings: AMR_* variables, see docs/API.md)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes, each with every model")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--model-repository", type=Path, metavar="DIR",
                       help="serve every bundle (subfolder with a manifest.json) of DIR, each under its manifest's "
                            "name (default: the shipped models/ folder, or $AMR_MODEL_REPOSITORY); a request that "
                            "names no model gets indoor, or the first model when indoor is not served")
    which.add_argument("--bundle", type=Path, help="serve this one bundle folder instead (or $AMR_BUNDLE)")
    p.add_argument("--models", metavar="A,B", help="serve only these models of the repository (or $AMR_MODELS)")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    p.set_defaults(func=_run_serve)


def _run_serve(args) -> int:
    from .api.server import serve

    if args.bundle is not None and args.models:
        raise SystemExit("amr serve: --models chooses among a repository's bundles; --bundle serves one")
    return serve(args.host, args.port, args.workers, args.bundle, args.log_level, args.model_repository, args.models)


def _add_plugin_commands(subparsers) -> None:
    """Subcommands other packages contribute through the `amr.commands` entry point group.

    The training side (export/) adds synth, train and export this way, so the
    runtime never imports it by name and works where it is not installed.
    """
    from importlib.metadata import entry_points

    for entry in sorted(entry_points(group="amr.commands"), key=lambda e: e.name):
        try:
            entry.load()(subparsers)
        except ImportError as exc:
            p = subparsers.add_parser(entry.name, help=f"(unavailable: {exc})")
            p.set_defaults(func=lambda args, name=entry.name, exc=exc: _missing(name, exc))


def _missing(command: str, exc: Exception) -> int:
    print(f"amr {command} is unavailable here: {exc}", file=sys.stderr)
    return 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="amr", description="AMR point cloud registration")
    subparsers = parser.add_subparsers(dest="command", required=True)
    for add in (_add_register, _add_batch, _add_serve, _add_eval, _add_methods, _add_plugin_commands):
        add(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .errors import AmrError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (AmrError, OSError) as exc:
        # the package's own errors and unreadable files: a message and exit 2; anything else is a
        # bug and keeps its traceback
        print(f"amr {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # what finished is on disk (eval reports, batch results lines); a rerun picks up from there
        print(f"amr {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

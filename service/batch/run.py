"""`amr batch`: register the scans of a folder, pair by pair, with the bundle runtime.

The backbone runs once per scan, not once per pair it is in:

    phase 1  encode every scan some unfinished pair needs (in parallel) and keep each
             `EncodedCloud` in a cache folder next to the results file
    phase 2  register the pairs (in parallel) from the cached encodings

Results go to a JSON-lines file, one line per pair, written and flushed as each pair completes,
so a killed batch loses at most the pairs in flight. A rerun with the same results file skips
every pair that already has a complete line, a success or a recorded error alike: an error
usually comes from the scan (unreadable, NaN points) and would only repeat; `retry_errors`
(`--retry-errors`) drops the error lines and runs those pairs again. A partial last line (a run
killed while writing it) is cut off and its pair redone. The file belongs to one configuration:
a rerun with other options does not redo the pairs it already holds.

Beside the results, a batch of consecutive (or all) pairs writes the trajectory that chains the
consecutive pairs, scan 0 being the world frame, in two common formats (see `write_trajectories`):
results.jsonl -> results.kitti.txt and results.tum.txt.

A folder of depth images (16-bit PNG) is read with one `DepthCamera` for every scan; the text
files beside them (poses, intrinsics, associations) are not scans then.

Parallelism is behind the small `Executor` protocol: a process pool (each worker loads the
runtime once) or in-process serial execution; any engine with `map_unordered` can be plugged in.
"""


from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from amr.errors import OptionsError
from amr.io import (
    DepthCamera,
    MissingIntrinsicsError,
    read_point_cloud,
)
from amr.runtime.bundle import DEFAULT_BUNDLE, BundleError
from amr.runtime.runtime import RegistrationOptions, Runtime
from amr.runtime.scale import ScaleChoice

from .cache import encoding_cache_folder, encoding_cache_path
from .executors import Executor, ProcessExecutor, SerialExecutor
from .plan import DEPTH_IMAGE_FORMATS, PAIR_MODES, PlannedPair, discover_scans, plan_pairs
from .results import ProgressLine, read_results, write_merged_cloud, write_trajectories
from .workers import (
    _RUNTIMES,
    BundleKey,
    EncodeTask,
    PairTask,
    encode_scan,
    load_worker_runtime,
    pair_error_record,
    register_cached_pair,
)


@dataclass
class BatchSummary:
    """What a batch did. done / failed: pairs registered / recorded as errors by this run;
    skipped: pairs an earlier run had finished; backbone_runs: scans this run encoded (the
    others came from the cache); registered / not_registered: this run's done pairs by their
    calibrated flag (not_registered_pairs names the second kind: check them); scale: the voxel
    every scan was encoded at and why; pairs_per_second: (done + failed) / seconds; trajectory:
    the KITTI and TUM files written and the scans they leave out (None: not a chain of pairs)."""

    scans: int
    pairs: int
    done: int = 0
    failed: int = 0
    skipped: int = 0
    backbone_runs: int = 0
    encodings_reused: int = 0
    registered: int = 0
    not_registered: int = 0
    not_registered_pairs: list[str] = field(default_factory=list)
    scale: dict[str, Any] | None = None
    failed_scans: dict[str, dict] = field(default_factory=dict)
    seconds: float = 0.0
    encode_seconds: float = 0.0
    register_seconds: float = 0.0
    merged: dict[str, Any] | None = None
    trajectory: dict[str, Any] | None = None

    @property
    def pairs_per_second(self) -> float:
        return (self.done + self.failed) / self.seconds if self.seconds > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        summary = {name: getattr(self, name) for name in self.__dataclass_fields__}
        summary["pairs_per_second"] = self.pairs_per_second
        return summary


def batch_scale(runtime: Runtime, options: RegistrationOptions, scan_by_name: dict[str, Path],
                plan: list[PlannedPair], camera: DepthCamera | None = None) -> ScaleChoice:
    """One voxel for the whole folder (each scan is encoded once and reused in every pair): the
    scale the runtime chooses for the first planned pair (see amr.runtime.scale)."""
    if not plan:
        return ScaleChoice(options.voxel_size or runtime.manifest.reference_voxel, "given", (0, 0))
    limits = runtime.manifest.limits
    first = plan[0]
    clouds = [read_point_cloud(scan_by_name[name], min_points=limits.min_points, max_points=limits.max_points,
                               camera=camera)
              for name in (first.source, first.target)]
    return runtime.choose_scale(clouds[0], clouds[1], options)


def load_bundle_runtime(bundle: Path | str | None, threads: int) -> Runtime:
    """The runtime of `bundle`, or of models/indoor, with a clear error when there is none."""
    if bundle is None and not DEFAULT_BUNDLE.is_dir():
        raise BundleError(f"no bundle at {DEFAULT_BUNDLE} (the default): pass --bundle DIR or set $AMR_BUNDLE, "
                          "or export one with `amr export`")
    return Runtime.load(bundle, threads=threads)


def run_batch(
    scan_dir: Path,
    out: Path,
    pairs: str | Path = "consecutive",
    bundle: Path | str | None = None,
    options: RegistrationOptions | None = None,
    workers: int = 1,
    threads: int = 1,
    merged: Path | None = None,
    quiet: bool = True,
    retry_errors: bool = False,
    executor: Executor | None = None,
    on_result: Callable[[dict], None] | None = None,
    camera: DepthCamera | None = None,
) -> BatchSummary:
    """Registers the planned pairs of the scans in scan_dir, appending results to out (JSONL).

    pairs: "consecutive", "all" or a pair list file (see plan_pairs). workers: processes of
    the default executor (1: in this process); executor: another engine instead. merged: also
    write every scan brought into the first scan's frame through the chain of consecutive
    transforms, voxel-downsampled (consecutive pairs only). on_result: called with each results
    line once it is written (an exception there stops the batch; what was written stays).
    camera: the intrinsics and depth scale of a folder of depth images. With pairs "consecutive"
    or "all", the trajectory files are written beside out (see write_trajectories).
    """
    start = time.perf_counter()
    options = options or RegistrationOptions()
    if options.init is not None:
        raise OptionsError("a batch takes no initial transform: one init cannot fit every pair")
    if merged is not None and pairs != "consecutive":
        raise OptionsError("merged output chains consecutive pairs: use pairs='consecutive'")
    if merged is not None and Path(merged).resolve().parent == Path(scan_dir).resolve():
        raise OptionsError("write the merged cloud outside the scan folder: a rerun would take it for a scan")
    chained = isinstance(pairs, str) and pairs in PAIR_MODES
    if chained and Path(out).resolve().parent == Path(scan_dir).resolve():
        raise OptionsError("write the results outside the scan folder: the trajectory files beside them "
                         "(.kitti.txt, .tum.txt) would be taken for scans by a rerun")
    scans = discover_scans(scan_dir)
    if camera is None and any(scan.suffix.lower().lstrip(".") in DEPTH_IMAGE_FORMATS for scan in scans):
        # once for the folder, rather than once per scan
        raise MissingIntrinsicsError(f"{scan_dir} holds depth images: give their intrinsics (--intrinsics) "
                                     "and depth scale")
    scan_by_name = {scan.name: scan for scan in scans}
    plan = plan_pairs(list(scan_by_name), pairs)
    runtime = load_bundle_runtime(bundle, threads)
    scale = batch_scale(runtime, options, scan_by_name, plan, camera)
    voxel = scale.voxel_size
    # a step count the bundle lacks fails here, once, rather than in every pair
    runtime.manifest.schedule(runtime.manifest.default_steps if options.steps is None else options.steps)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    records = read_results(out, retry_errors)
    summary = BatchSummary(scans=len(scans), pairs=len(plan), scale=scale.to_dict())
    todo = [pair for pair in plan if pair.id not in records]
    summary.skipped = len(plan) - len(todo)

    key = BundleKey(str(runtime.directory.resolve()), runtime.manifest.files[runtime.manifest.backbone.file],
                    threads)
    _RUNTIMES[key] = runtime  # in-process execution reuses the runtime loaded above
    own_executor = executor is None
    if executor is None:
        executor = SerialExecutor() if workers <= 1 else ProcessExecutor(workers, load_worker_runtime, (key,))
    cache_folder = encoding_cache_folder(out)
    try:
        needed = sorted({name for pair in todo for name in (pair.source, pair.target)})
        cache_paths = {name: encoding_cache_path(cache_folder, scan_by_name[name], runtime, voxel, camera)
                       for name in needed}
        to_encode = [EncodeTask(name, str(scan_by_name[name]), str(cache_paths[name]), voxel, key, camera)
                     for name in needed if not cache_paths[name].is_file()]
        summary.encodings_reused = len(needed) - len(to_encode)
        encode_start = time.perf_counter()
        progress = ProgressLine(len(to_encode), "encode", "scans", quiet)
        for outcome in executor.map_unordered(encode_scan, to_encode):
            summary.backbone_runs += outcome.backbone_ran
            if outcome.error is not None:
                summary.failed_scans[outcome.name] = outcome.error
            progress.advance(outcome.error is not None)
        progress.finish()
        summary.encode_seconds = time.perf_counter() - encode_start

        register_start = time.perf_counter()
        progress = ProgressLine(len(todo), "register", "pairs", quiet)
        with open(out, "a") as results_file:
            def write(record: dict) -> None:
                results_file.write(json.dumps(record) + "\n")
                results_file.flush()  # as each pair completes: a killed batch keeps what it finished
                records[record["id"]] = record
                failed = "error" in record
                summary.failed += failed
                summary.done += not failed
                if not failed and record.get("registered") is not None:
                    summary.registered += bool(record["registered"])
                    if not record["registered"]:
                        summary.not_registered += 1
                        summary.not_registered_pairs.append(record["id"])
                progress.advance(failed)
                if on_result is not None:
                    on_result(record)

            tasks = []
            for pair in todo:
                broken = [name for name in (pair.source, pair.target) if name in summary.failed_scans]
                if broken:
                    reason = summary.failed_scans[broken[0]]
                    write(pair_error_record(pair, {"code": reason["code"],
                                                   "message": f"scan {broken[0]}: {reason['message']}"}))
                else:
                    tasks.append(PairTask(pair, str(scan_by_name[pair.source]), str(scan_by_name[pair.target]),
                                          str(cache_paths[pair.source]), str(cache_paths[pair.target]),
                                          options, key, camera))
            for record in executor.map_unordered(register_cached_pair, tasks):
                write(record)
        progress.finish()
        summary.register_seconds = time.perf_counter() - register_start
    finally:
        if own_executor:
            executor.close()
        _RUNTIMES.pop(key, None)

    if merged is not None:
        summary.merged = write_merged_cloud(Path(merged), scans, records, voxel, camera)
    if chained:
        summary.trajectory = write_trajectories(out, scans, records)
    summary.seconds = time.perf_counter() - start
    return summary



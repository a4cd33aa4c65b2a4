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

import concurrent.futures
import hashlib
import json
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from amr.errors import InputError, OptionsError
from amr.geometry import apply, grid_subsample, invert
from amr.io import (
    SUPPORTED_FORMATS,
    DepthCamera,
    MissingIntrinsicsError,
    PointCloudError,
    read_point_cloud,
    write_atomically,
    write_point_cloud,
)

from .bundle import DEFAULT_BUNDLE, BundleError
from .encodings import encoding_bytes, load_encoding
from .runtime import RegistrationOptions, Runtime
from .scale import ScaleChoice

PAIR_MODES = ("consecutive", "all")
ENCODING_CACHE_SUFFIX = ".encodings"
# Part of every cache key (3: portable .npz files, amr.runtime.encodings; 1-2 were pickles).
ENCODING_CACHE_FORMAT = 3

Item = TypeVar("Item")
Result = TypeVar("Result")


# --- scans and pairs ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PlannedPair:
    """One registration to run: source and target are scan file names in the batch folder."""

    source: str
    target: str

    @property
    def id(self) -> str:
        return f"{self.source}->{self.target}"


DEPTH_IMAGE_FORMATS = ("png",)


def discover_scans(folder: Path) -> list[Path]:
    """The point cloud files of a folder (readable extensions, not recursive), sorted by name.

    A folder that holds depth images: its depth images alone, since depth datasets keep text
    files beside them (7-Scenes' frame-*.pose.txt, TUM's associations) that would read as XYZ.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} is not a folder")
    scans = sorted((p for p in folder.iterdir()
                    if p.is_file() and p.suffix.lower().lstrip(".") in SUPPORTED_FORMATS),
                   key=lambda p: p.name)
    depth_images = [p for p in scans if p.suffix.lower().lstrip(".") in DEPTH_IMAGE_FORMATS]
    if depth_images:
        scans = depth_images
    if len(scans) < 2:
        raise InputError(f"{folder} holds {len(scans)} point cloud file(s) "
                         f"({', '.join('.' + f for f in SUPPORTED_FORMATS)}); a batch needs at least 2")
    return scans


def plan_pairs(scan_names: list[str], how: str | Path) -> list[PlannedPair]:
    """The pairs to register: "consecutive" (i, i+1), "all" (i < j), or a text file of
    `source target` scan names, one pair per line (blank lines and `#` comments ignored)."""
    if isinstance(how, str) and how in PAIR_MODES:
        if how == "consecutive":
            return [PlannedPair(a, b) for a, b in zip(scan_names, scan_names[1:], strict=False)]
        return [PlannedPair(a, b) for i, a in enumerate(scan_names) for b in scan_names[i + 1:]]
    path = Path(how)
    if not path.is_file():
        raise FileNotFoundError(f"--pairs {how}: not {' or '.join(PAIR_MODES)}, and no such pair list file")
    known, pairs, seen = set(scan_names), [], set()
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        where = f"{path.name} line {number}"
        if len(words) != 2:
            raise InputError(f"{where}: expected `source target`, got {line.strip()!r}")
        unknown = [name for name in words if name not in known]
        if unknown:
            raise InputError(f"{where}: no scan named {', '.join(unknown)} in the folder "
                             f"(scans: {', '.join(scan_names[:5])}{', ...' if len(scan_names) > 5 else ''})")
        if words[0] == words[1]:
            raise InputError(f"{where}: a scan cannot be registered onto itself ({words[0]})")
        pair = PlannedPair(words[0], words[1])
        if pair.id in seen:
            raise InputError(f"{where}: the pair {words[0]} {words[1]} is listed twice")
        seen.add(pair.id)
        pairs.append(pair)
    if not pairs:
        raise InputError(f"{path}: lists no pairs")
    return pairs


# --- executors -----------------------------------------------------------------------------------


class Executor(Protocol):
    """Runs fn on every item and yields the results as they complete, in any order.
    fn and the items must pickle when the executor runs them in other processes."""

    def map_unordered(self, fn: Callable[[Item], Result], items: Iterable[Item]) -> Iterator[Result]: ...


class SerialExecutor:
    """In this process, one item after another (workers=1, tests, debugging)."""

    def map_unordered(self, fn: Callable[[Item], Result], items: Iterable[Item]) -> Iterator[Result]:
        for item in items:
            yield fn(item)

    def close(self) -> None:
        pass


def _worker_start(parent_pid: int, initializer: Callable[..., None] | None, initargs: tuple) -> None:
    """Runs first in every worker: Ctrl-C is the parent's to handle (it stops the pool), and a
    worker whose parent is gone (killed, even with SIGKILL, which runs no cleanup) exits within
    a second instead of living on with its runtime's memory."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(WORKER_WATCH_S)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    if initializer is not None:
        initializer(*initargs)


WORKER_WATCH_S = 0.5


class ProcessExecutor:
    """A pool of worker processes; `initializer(*initargs)` runs once in each (load the runtime).

    Spawned, not forked: the parent holds onnxruntime sessions and their threads, which a fork
    would copy in an undefined state. Workers exit by themselves when the parent dies.
    """

    def __init__(self, workers: int, initializer: Callable[..., None] | None = None,
                 initargs: tuple = ()) -> None:
        self.pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_start, initargs=(os.getpid(), initializer, initargs))

    def map_unordered(self, fn: Callable[[Item], Result], items: Iterable[Item]) -> Iterator[Result]:
        futures = [self.pool.submit(fn, item) for item in items]
        try:
            for future in concurrent.futures.as_completed(futures):
                yield future.result()
        finally:  # the consumer stopped early (an interrupt): drop what has not started
            for future in futures:
                future.cancel()

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """Tasks on a dask.distributed cluster: `scheduler` is "local" or "local:N" (a LocalCluster of
    N single-threaded worker processes on this machine, default 2) or a scheduler's address
    (`dask scheduler` elsewhere, `dask worker ADDRESS` on each machine). Workers load the runtime
    once each, on their first task, from the same bundle path; scans and the encoding cache must
    be at the same paths on every machine (a shared folder). Results come back to this process,
    which alone writes them, so resuming works as with any executor.
    """

    def __init__(self, scheduler: str) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise OptionsError("--scheduler needs dask.distributed (pip install 'amr-registration[dask]')") from exc
        self.cluster = None
        if scheduler == "local" or scheduler.startswith("local:"):
            count = scheduler.partition(":")[2] or "2"
            if not count.isdigit() or int(count) < 1:
                raise OptionsError(f"--scheduler local:N takes a worker count, got {scheduler!r}")
            self.cluster = LocalCluster(n_workers=int(count), threads_per_worker=1, processes=True,
                                        dashboard_address=None, silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
        else:
            self.client = Client(scheduler, timeout="30s")

    def map_unordered(self, fn: Callable[[Item], Result], items: Iterable[Item]) -> Iterator[Result]:
        from distributed import as_completed

        items = list(items)
        if not items:
            return
        # pure=False: two equal tasks (a rerun) are both run, as with the other executors
        futures = self.client.map(fn, items, pure=False)
        try:
            for future in as_completed(futures):
                yield future.result()
        finally:
            self.client.cancel(futures)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


# --- what the workers run --------------------------------------------------------------------------

@dataclass(frozen=True)
class BundleKey:
    """What a worker needs to find or load the runtime: the bundle folder, its backbone's sha256
    (so a re-exported bundle in the same folder is not mistaken for the old one), ORT threads."""

    directory: str
    backbone_sha256: str
    threads: int


# One runtime per process and bundle, loaded by the pool initializer (or seeded by run_batch for
# in-process execution) and reused by every task the process runs.
_RUNTIMES: dict[BundleKey, Runtime] = {}


def load_worker_runtime(key: BundleKey) -> Runtime:
    """The process's runtime for this bundle, loaded on first use (the pool initializer)."""
    runtime = _RUNTIMES.get(key)
    if runtime is None:
        # the parent verified the bundle's sha256 already; each worker need not hash it again
        runtime = _RUNTIMES[key] = Runtime.load(key.directory, key.threads, verify=False)
    return runtime


def error_info(exc: BaseException) -> dict[str, str]:
    """{"code", "message"} for a results line: the API code of point cloud errors, else a
    code from the exception's kind."""
    if isinstance(exc, PointCloudError):
        code = exc.code
    elif isinstance(exc, FileNotFoundError):
        code = "file_not_found"
    elif isinstance(exc, MemoryError):
        code = "out_of_memory"
    elif isinstance(exc, ValueError):
        code = "invalid_argument"
    else:
        code = "internal_error"
    return {"code": code, "message": str(exc) or type(exc).__name__}


@dataclass(frozen=True)
class EncodeTask:
    """Encode one scan (file at path) at voxel (data units) and write it to cache_path (.npz)."""

    name: str
    path: str
    cache_path: str
    voxel: float
    bundle: BundleKey
    camera: DepthCamera | None = None


@dataclass(frozen=True)
class EncodeOutcome:
    """backbone_ran: the scan passed validation and went through the backbone."""

    name: str
    backbone_ran: bool
    error: dict[str, str] | None = None


def encode_scan(task: EncodeTask) -> EncodeOutcome:
    """Reads, validates and encodes one scan; any failure becomes the outcome's error."""
    backbone_ran = False
    try:
        runtime = load_worker_runtime(task.bundle)
        limits = runtime.manifest.limits
        points = read_point_cloud(task.path, min_points=limits.min_points, max_points=limits.max_points,
                                  camera=task.camera)
        backbone_ran = True
        encoded = runtime.encode(points, task.voxel, task.name, validated=True)
        write_atomically(Path(task.cache_path), encoding_bytes(encoded))
    except Exception as exc:  # a bad scan fails its pairs, never the batch
        return EncodeOutcome(task.name, backbone_ran, error_info(exc))
    return EncodeOutcome(task.name, backbone_ran)


@dataclass(frozen=True)
class PairTask:
    """Register one pair from the cached encodings (and the raw scans when refining)."""

    pair: PlannedPair
    src_path: str
    tgt_path: str
    src_cache: str
    tgt_cache: str
    options: RegistrationOptions
    bundle: BundleKey
    camera: DepthCamera | None = None


def register_cached_pair(task: PairTask) -> dict[str, Any]:
    """One results line: the registration of the pair, or its error."""
    start = time.perf_counter()
    try:
        runtime = load_worker_runtime(task.bundle)
        src, tgt = load_encoding(Path(task.src_cache)), load_encoding(Path(task.tgt_cache))
        src_points = tgt_points = None
        if task.options.refine is not None:  # the classical refinement works on the raw points
            src_points = read_point_cloud(task.src_path, camera=task.camera)
            tgt_points = read_point_cloud(task.tgt_path, camera=task.camera)
        timings = {"load_s": time.perf_counter() - start}
        result = runtime.register_encoded(src, tgt, task.options, src_points, tgt_points, timings)
    except Exception as exc:  # recorded in the results; the batch goes on
        return pair_error_record(task.pair, error_info(exc))
    record = {"id": task.pair.id, "source": task.pair.source, "target": task.pair.target, **result.to_dict()}
    record["timings"]["total_s"] = time.perf_counter() - start
    return record


def pair_error_record(pair: PlannedPair, error: dict[str, str]) -> dict[str, Any]:
    return {"id": pair.id, "source": pair.source, "target": pair.target, "error": error}


# --- the encoding cache ----------------------------------------------------------------------------


def encoding_cache_folder(out: Path) -> Path:
    """Where the encodings of a results file live: results.jsonl -> results.encodings/."""
    return out.parent / (out.stem + ENCODING_CACHE_SUFFIX)


def encoding_cache_path(folder: Path, scan: Path, runtime: Runtime, voxel: float,
                        camera: DepthCamera | None = None) -> Path:
    """The cache file of one scan's encoding. Its name hashes what the encoding depends on: the
    scan (path, and size and modification time, so an edited scan is re-encoded), the bundle
    (name, version and backbone sha256), the voxel (data units) and, for a depth image, the
    camera that back-projects it."""
    manifest = runtime.manifest
    stat = scan.stat()
    parts = [ENCODING_CACHE_FORMAT, scan.resolve(), stat.st_size, stat.st_mtime_ns, manifest.name, manifest.version,
             manifest.files[manifest.backbone.file], repr(float(voxel))]
    if scan.suffix.lower().lstrip(".") in DEPTH_IMAGE_FORMATS:
        parts.append(repr(camera))
    key = "|".join(map(str, parts))
    return folder / f"{scan.stem}-{hashlib.sha256(key.encode()).hexdigest()[:20]}.npz"


# --- the results file ------------------------------------------------------------------------------


def read_results(out: Path, retry_errors: bool = False) -> dict[str, dict]:
    """The complete lines of an earlier run's results file, by pair id (the last line wins).

    Repairs the file for appending: a partial last line (no newline: the run was killed while
    writing it) is cut off, and with retry_errors the error lines are removed (the file is
    rewritten through a rename). A malformed line elsewhere is not ours to guess at: ValueError.
    """
    if not out.is_file():
        return {}
    data = out.read_bytes()
    complete_end = data.rfind(b"\n") + 1
    if complete_end < len(data):
        with open(out, "r+b") as f:
            f.truncate(complete_end)
    records: dict[str, dict] = {}
    for number, line in enumerate(data[:complete_end].decode("utf-8", errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise InputError(f"{out} line {number} is not JSON ({exc}); remove or fix that line") from exc
        if not isinstance(record, dict) or not isinstance(record.get("id"), str):
            raise InputError(f"{out} line {number} is not a batch result (no pair id)")
        records[record["id"]] = record
    if retry_errors and any("error" in r for r in records.values()):
        records = {pair_id: r for pair_id, r in records.items() if "error" not in r}
        write_atomically(out, "".join(json.dumps(r) + "\n" for r in records.values()).encode())
    return records


class ProgressLine:
    """A tqdm bar of one phase on stderr, shown only on a terminal (a log file or a pipe gets no
    carriage-return noise) and never when quiet; counts the failures in its postfix."""

    def __init__(self, total: int, phase: str, unit: str, quiet: bool) -> None:
        from tqdm import tqdm

        self.done = self.failed = 0
        self.bar = tqdm(total=total, desc=phase, unit=f" {unit}", file=sys.stderr, leave=True,
                        disable=quiet or not sys.stderr.isatty())

    def advance(self, failed: bool = False) -> None:
        self.done += 1
        self.failed += failed
        if failed:
            self.bar.set_postfix(failed=self.failed, refresh=False)
        self.bar.update()

    def finish(self) -> None:
        self.bar.close()


# --- the batch -------------------------------------------------------------------------------------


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


def chain_to_first_frame(scan_names: list[str], records: dict[str, dict]) -> tuple[list[np.ndarray], list[str]]:
    """Transforms (4, 4) bringing scans 0..k into scan 0's frame through the consecutive pairs'
    results, for the longest unbroken prefix k; and the names of the scans after the first
    missing or failed pair (their chain to scan 0 is broken)."""
    to_first = [np.eye(4)]
    for index, (source, target) in enumerate(zip(scan_names, scan_names[1:], strict=False)):
        record = records.get(PlannedPair(source, target).id)
        if record is None or "error" in record:
            return to_first, scan_names[index + 1:]
        # the pair maps scan i into scan i+1's frame, so scan i+1 reaches scan i by its inverse
        to_first.append(to_first[-1] @ invert(np.asarray(record["transform"], dtype=np.float64)))
    return to_first, []


def write_merged_cloud(path: Path, scans: list[Path], records: dict[str, dict], voxel: float,
                       camera: DepthCamera | None = None) -> dict[str, Any]:
    """Writes the scans reachable from the first through consecutive results, in its frame,
    downsampled to voxel (data units), and says which scans were left out."""
    to_first, broken = chain_to_first_frame([scan.name for scan in scans], records)
    # downsampling each scan first bounds the memory of the union for large scans
    moved = [grid_subsample(apply(transform, read_point_cloud(scan, camera=camera)), voxel)
             for scan, transform in zip(scans, to_first, strict=False)]
    points = grid_subsample(np.concatenate(moved), voxel)
    write_point_cloud(path, points)
    return {"path": str(path), "scans": len(moved), "points": len(points), "skipped_scans": broken}


def trajectory_paths(out: Path) -> tuple[Path, Path]:
    """The KITTI and TUM trajectory files of a results file: results.jsonl -> results.kitti.txt,
    results.tum.txt."""
    return out.parent / (out.stem + ".kitti.txt"), out.parent / (out.stem + ".tum.txt")


def tum_timestamp(scan: Path, index: int) -> str:
    """A scan's TUM timestamp: its file stem when that is a number (TUM names frames by their
    time, 1305031102.175304.png), else its index in the folder."""
    try:
        float(scan.stem)
    except ValueError:
        return str(index)
    return scan.stem


def write_trajectories(out: Path, scans: list[Path], records: dict[str, dict]) -> dict[str, Any]:
    """Writes the poses of the scans that the consecutive results chain to scan 0 (the world
    frame: its pose is the identity), one line per scan in folder order, in two formats:

      KITTI odometry  12 numbers: the pose's top 3 rows (R | t), row-major
      TUM RGB-D       timestamp tx ty tz qx qy qz qw (unit quaternion, scalar last)

    A pose maps the scan's points into scan 0's frame (p_0 = R p_i + t), in the data's units.
    The chain stops at the first missing or failed consecutive pair; the scans after it are
    named in "skipped_scans" and have no line.
    """
    from scipy.spatial.transform import Rotation

    to_first, broken = chain_to_first_frame([scan.name for scan in scans], records)
    kitti_path, tum_path = trajectory_paths(out)
    kitti_lines, tum_lines = [], []
    for index, (scan, pose) in enumerate(zip(scans, to_first, strict=False)):
        kitti_lines.append(" ".join(f"{value:.9e}" for value in pose[:3, :4].reshape(-1)))
        quaternion = Rotation.from_matrix(pose[:3, :3]).as_quat()  # x, y, z, w
        tum_lines.append(" ".join([tum_timestamp(scan, index), *(f"{value:.9f}" for value in pose[:3, 3]),
                                   *(f"{value:.9f}" for value in quaternion)]))
    write_atomically(kitti_path, ("\n".join(kitti_lines) + "\n").encode())
    write_atomically(tum_path, ("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(tum_lines) + "\n").encode())
    return {"kitti": str(kitti_path), "tum": str(tum_path), "scans": len(to_first), "skipped_scans": broken}

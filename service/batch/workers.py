"""What the batch's workers run: encode one scan into the cache, register one cached pair."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from amr.io import (
    DepthCamera,
    PointCloudError,
    read_point_cloud,
    write_atomically,
)
from amr.runtime.encodings import encoding_bytes, load_encoding
from amr.runtime.runtime import RegistrationOptions, Runtime

from .plan import PlannedPair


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



"""The batch's encoding cache: one portable `.npz` per scan, named by what it depends on."""

from __future__ import annotations

import hashlib
from pathlib import Path

from amr.io import (
    DepthCamera,
)
from amr.runtime.runtime import Runtime

from .plan import DEPTH_IMAGE_FORMATS

ENCODING_CACHE_SUFFIX = ".encodings"
# Part of every cache key (3: portable .npz files, amr.runtime.encodings; 1-2 were pickles).
ENCODING_CACHE_FORMAT = 3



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



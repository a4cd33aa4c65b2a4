"""The batch's encoding cache: one portable `.npz` per scan, named by what it depends on."""

from __future__ import annotations

from pathlib import Path

from amr.io import (
    DepthCamera,
)
from amr.runtime.encodings import encoding_file_name
from amr.runtime.runtime import Runtime

from .plan import DEPTH_IMAGE_FORMATS

ENCODING_CACHE_SUFFIX = ".encodings"
def encoding_cache_folder(out: Path) -> Path:
    """Where the encodings of a results file live: results.jsonl -> results.encodings/."""
    return out.parent / (out.stem + ENCODING_CACHE_SUFFIX)


def encoding_cache_path(folder: Path, scan: Path, runtime: Runtime, voxel: float,
                        camera: DepthCamera | None = None) -> Path:
    """The cache file of one scan's encoding by a bundle (`amr.runtime.encodings.encoding_file_name`:
    the scan, the bundle's name, version and backbone sha256, the voxel in data units and, for a
    depth image, the camera that back-projects it)."""
    manifest = runtime.manifest
    model_key = f"{manifest.name}|{manifest.version}|{manifest.files[manifest.backbone.file]}"
    extra = repr(camera) if Path(scan).suffix.lower().lstrip(".") in DEPTH_IMAGE_FORMATS else ""
    return folder / encoding_file_name(scan, model_key, voxel, extra)

"""An encoded cloud as a portable file: plain arrays in an `.npz`, no pickle.

A pickle names the classes it holds by module and runs code on load, so it neither survives a
change of the package's layout nor may be read from a shared folder one does not trust. An
`.npz` of arrays does both: any machine with numpy reads it, whatever the version of this
package, and loading it runs nothing (`allow_pickle=False`). What a cloud's encoding holds:
its model frame, fine points and superpoints, patches, backbone features and pyramid; the
KD-tree is rebuilt on load (it is cheap and not portable), the per-process tensor cache is not
kept.
"""

from __future__ import annotations

import hashlib
import io
import zipfile
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from amr.errors import InputError
from amr.geometry.frames import ScaledFrame
from amr.geometry.patches import Patches
from amr.geometry.pyramid import Pyramid

from .chain import EncodedCloud

ENCODING_FORMAT = 1
PATCH_FIELDS = ("point_to_node", "node_knn_indices", "node_knn_masks", "node_masks")
PYRAMID_FIELDS = ("points", "neighbors", "subsampling", "upsampling")


def encoding_file_name(scan: Path, model_key: str, voxel: float, extra: str = "") -> str:
    """The cache file name of one scan's encoding, the same scheme wherever encodings are cached
    (the batch's cache, the step trainer's feature store). It hashes what the encoding depends
    on: the format, the scan (resolved path, size and modification time, so an edited scan is
    encoded again), the model (`model_key`: a bundle's name, version and backbone sha256, or a
    torch checkpoint's sha256), the data voxel, and `extra` (a depth image's camera)."""
    scan = Path(scan)
    stat = scan.stat()
    parts = [ENCODING_FORMAT, scan.resolve(), stat.st_size, stat.st_mtime_ns, model_key, repr(float(voxel)), extra]
    return f"{scan.stem}-{hashlib.sha256('|'.join(map(str, parts)).encode()).hexdigest()[:20]}.npz"


def encoding_bytes(cloud: EncodedCloud) -> bytes:
    """The `.npz` bytes of one encoded cloud (see the module docstring)."""
    arrays: dict[str, np.ndarray] = {
        "format": np.array(ENCODING_FORMAT), "centre": np.asarray(cloud.frame.centre),
        "scale": np.array(cloud.frame.scale), "points_f": cloud.points_f, "points_c": cloud.points_c,
        "feats_c": cloud.feats_c, "feats_f": cloud.feats_f,
    }
    if cloud.frame.rotation is not None:
        arrays["rotation"] = np.asarray(cloud.frame.rotation)
    if cloud.tilt_deg is not None:
        arrays["tilt_deg"] = np.array(cloud.tilt_deg)
    for name in PATCH_FIELDS:
        arrays[f"patches.{name}"] = getattr(cloud.patches, name)
    if cloud.pyramid is not None:
        for name in PYRAMID_FIELDS:
            for stage, array in enumerate(getattr(cloud.pyramid, name)):
                arrays[f"pyramid.{name}.{stage}"] = array
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def load_encoding(path: Path) -> EncodedCloud:
    """The encoded cloud of an `.npz` written from `encoding_bytes`; InputError when the file is
    unreadable or of another format (delete it: the batch encodes the scan again)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"cannot read the cached encoding {Path(path).name} ({exc}); delete it to re-encode") from exc
    if arrays.get("format") is None or int(arrays["format"]) != ENCODING_FORMAT:
        raise InputError(f"{Path(path).name} is not an encoding of format {ENCODING_FORMAT}; delete it to re-encode")
    try:
        frame = ScaledFrame(arrays["centre"], float(arrays["scale"]), arrays.get("rotation"))
        patches = Patches(*(arrays[f"patches.{name}"] for name in PATCH_FIELDS))
        pyramid = None
        if "pyramid.points.0" in arrays:
            pyramid = Pyramid(*(tuple(arrays[key] for key in sorted(
                (k for k in arrays if k.startswith(f"pyramid.{name}.")), key=lambda k: int(k.rsplit(".", 1)[1])))
                for name in PYRAMID_FIELDS))
        points_f = arrays["points_f"]
        return EncodedCloud(frame, points_f, arrays["points_c"], patches, arrays["feats_c"], arrays["feats_f"],
                            cKDTree(points_f), pyramid=pyramid,
                            tilt_deg=float(arrays["tilt_deg"]) if "tilt_deg" in arrays else None)
    except KeyError as exc:
        raise InputError(f"{Path(path).name} lacks {exc}; delete it to re-encode") from exc

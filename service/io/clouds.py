"""Reading and writing point clouds by file type: the entry points of amr.io.

All readers return (N, 3) float64 arrays in the file's own unit and frame (the service
rescales later, see ARCHITECTURE.md), validated by `validate_points`. Depth images are the
exception that needs more than the file: a `DepthCamera` (intrinsics, depth scale) turns them
into camera-frame metres. LAS/LAZ and E57 need the optional libraries of the `formats` extra.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .depth import DepthCamera, decode_depth_png
from .e57 import decode_e57, read_e57_file
from .errors import PointCloudDecodeError, UnsupportedFormatError
from .las import decode_las
from .npy import decode_npy, encode_npy
from .pcd import decode_pcd, encode_pcd
from .ply import decode_ply, encode_ply
from .text import decode_xyz, encode_xyz
from .validate import validate_points

# Formats accepted by read_point_cloud / decode_point_cloud, as file extensions.
# bin: KITTI velodyne scans; png: 16-bit depth images (with a DepthCamera).
SUPPORTED_FORMATS: tuple[str, ...] = ("ply", "pcd", "xyz", "txt", "csv", "npy", "bin", "las", "laz", "e57", "png")
# Formats write_point_cloud can produce.
WRITABLE_FORMATS: tuple[str, ...] = ("ply", "pcd", "xyz", "txt", "npy")

_DECODERS: dict[str, Callable[..., np.ndarray]] = {
    "ply": decode_ply,
    "pcd": decode_pcd,
    "xyz": decode_xyz,
    "txt": decode_xyz,
    "csv": decode_xyz,
    "npy": decode_npy,
    "bin": lambda data, name: decode_velodyne_bin(data, name),
}
# The readers that take max_points: those whose headers declare a count refuse an oversized one
# before reading the body; a text table stops at its first row past it.
_COUNTED_DECODERS: dict[str, Callable[[bytes, str, int | None], np.ndarray]] = {
    "ply": decode_ply,
    "pcd": decode_pcd,
    "xyz": decode_xyz,
    "txt": decode_xyz,
    "csv": decode_xyz,
    "las": decode_las,
    "laz": decode_las,
    "e57": decode_e57,
}


def normalize_format(fmt: str) -> str:
    """'.PLY', 'ply' -> 'ply'; raises UnsupportedFormatError for anything unknown."""
    key = fmt.strip().lower().lstrip(".")
    if key not in SUPPORTED_FORMATS:
        shown = fmt if fmt else "(none)"
        raise UnsupportedFormatError(
            f"unsupported point cloud format '{shown}', expected one of "
            f"{', '.join('.' + f for f in SUPPORTED_FORMATS)}"
        )
    return key


def format_from_path(path: str | os.PathLike[str]) -> str:
    """The normalised format of a file, from its extension."""
    suffix = Path(path).suffix
    try:
        return normalize_format(suffix)
    except UnsupportedFormatError as exc:
        raise UnsupportedFormatError(f"{Path(path).name}: {exc}") from None


def decode_point_cloud(
    data: bytes,
    fmt: str,
    name: str = "<upload>",
    min_points: int = 1,
    max_points: int | None = None,
    check_degenerate: bool = True,
    camera: DepthCamera | None = None,
) -> np.ndarray:
    """Decodes an in-memory file (an upload) into validated (N, 3) float64 points.

    Args:
        data: the file's bytes.
        fmt: the format, as an extension with or without the dot ("ply", ".npy").
        name: how messages refer to the cloud (the upload's file name).
        min_points, max_points, check_degenerate: see `validate_points`.
        camera: intrinsics and depth scale of a depth image (png); ignored by the other formats.

    Raises:
        UnsupportedFormatError (FormatLibraryMissingError: an optional library is not installed),
        PointCloudDecodeError, InvalidPointCloudError, DepthCameraError (MissingIntrinsicsError).
    """
    key = normalize_format(fmt)
    if not data:
        raise PointCloudDecodeError(f"{name}: file is empty (0 bytes)")
    if key == "png":
        points = decode_depth_png(bytes(data), name, camera, max_points)
    elif key in _COUNTED_DECODERS:
        points = _COUNTED_DECODERS[key](bytes(data), name, max_points)
    else:
        points = _DECODERS[key](bytes(data), name)
    return validate_points(
        points, name=name, min_points=min_points, max_points=max_points,
        check_degenerate=check_degenerate,
    )  # fmt: skip


def read_point_cloud(
    path: str | os.PathLike[str],
    min_points: int = 1,
    max_points: int | None = None,
    check_degenerate: bool = True,
    camera: DepthCamera | None = None,
) -> np.ndarray:
    """Reads a point cloud file into validated (N, 3) float64 points, format from the extension.

    The default min_points=1 only refuses empty clouds; callers that register
    tighten it. camera: the intrinsics and depth scale a depth image (.png) needs.
    Raises FileNotFoundError or one of the PointCloudError subclasses.
    """
    path = Path(path)
    fmt = format_from_path(path)
    if fmt == "e57" and path.stat().st_size:  # libE57Format reads the file itself: no copy of its bytes
        points = read_e57_file(path, path.name, max_points)
        return validate_points(points, name=path.name, min_points=min_points, max_points=max_points,
                               check_degenerate=check_degenerate)
    return decode_point_cloud(
        path.read_bytes(), fmt, name=path.name, min_points=min_points,
        max_points=max_points, check_degenerate=check_degenerate, camera=camera,
    )  # fmt: skip


def write_point_cloud(path: str | os.PathLike[str], points: np.ndarray) -> Path:
    """Writes (N, 3) points; the extension picks the encoding.

    .ply: binary little endian float32; .pcd: binary float32; .xyz/.txt:
    text at float64 precision; .npy: float64. Parent folders are created.
    The points must be finite; returns the path written.
    """
    path = Path(path)
    fmt = format_from_path(path)
    if fmt not in WRITABLE_FORMATS:
        raise UnsupportedFormatError(
            f"{path.name}: cannot write '.{fmt}', writable: "
            f"{', '.join('.' + f for f in WRITABLE_FORMATS)}"
        )
    points = validate_points(points, name=path.name, min_points=1, check_degenerate=False)
    encoders: dict[str, Callable[[np.ndarray], bytes]] = {
        "ply": encode_ply,
        "pcd": encode_pcd,
        "xyz": encode_xyz,
        "txt": encode_xyz,
        "npy": encode_npy,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encoders[fmt](points))
    return path


def decode_velodyne_bin(data: bytes, name: str = "<upload>") -> np.ndarray:
    """Decodes a KITTI velodyne scan (float32 records x, y, z, reflectance; metres).

    Returns (N, 3) float64 x, y, z in the velodyne frame (x forward, y left, z up).
    """
    record = 4 * np.dtype("<f4").itemsize
    if len(data) % record:
        raise PointCloudDecodeError(
            f"{name}: KITTI velodyne .bin size {len(data)} is not a multiple of "
            f"{record} bytes (float32 x, y, z, reflectance)"
        )
    scan = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
    return scan[:, :3].astype(np.float64)


def read_velodyne_bin(
    path: str | os.PathLike[str], min_points: int = 1, check_degenerate: bool = True
) -> np.ndarray:
    """Reads a KITTI velodyne .bin into validated (N, 3) float64 metres."""
    path = Path(path)
    points = decode_velodyne_bin(path.read_bytes(), path.name)
    return validate_points(
        points, name=path.name, min_points=min_points, check_degenerate=check_degenerate
    )

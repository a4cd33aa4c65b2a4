"""Reading and writing point clouds by file type: the entry points of service.io.

All readers return (N, 3) float64 arrays in the file's own unit (the service
rescales later, see ARCHITECTURE.md), validated by `validate_points`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .errors import PointCloudDecodeError, UnsupportedFormatError
from .npy import decode_npy, encode_npy
from .pcd import decode_pcd, encode_pcd
from .ply import decode_ply, encode_ply
from .text import decode_xyz, encode_xyz
from .validate import validate_points

# Formats accepted by read_point_cloud / decode_point_cloud, as file extensions.
SUPPORTED_FORMATS: tuple[str, ...] = ("ply", "pcd", "xyz", "txt", "csv", "npy")
# Formats write_point_cloud can produce.
WRITABLE_FORMATS: tuple[str, ...] = ("ply", "pcd", "xyz", "txt", "npy")

_DECODERS: dict[str, Callable[[bytes, str], np.ndarray]] = {
    "ply": decode_ply,
    "pcd": decode_pcd,
    "xyz": decode_xyz,
    "txt": decode_xyz,
    "csv": decode_xyz,
    "npy": decode_npy,
}


def normalize_format(fmt: str) -> str:
    """'.PLY', 'ply' -> 'ply'; raises UnsupportedFormatError for anything unknown."""
    key = fmt.strip().lower().lstrip(".")
    if key not in _DECODERS:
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
) -> np.ndarray:
    """Decodes an in-memory file (an upload) into validated (N, 3) float64 points.

    Args:
        data: the file's bytes.
        fmt: the format, as an extension with or without the dot ("ply", ".npy").
        name: how messages refer to the cloud (the upload's file name).
        min_points, max_points, check_degenerate: see `validate_points`.

    Raises:
        UnsupportedFormatError, PointCloudDecodeError, InvalidPointCloudError.
    """
    key = normalize_format(fmt)
    decoder = _DECODERS[key]
    # the readers whose headers declare a count refuse an oversized one before reading the body
    points = decoder(bytes(data), name, max_points) if key in ("ply", "pcd") else decoder(bytes(data), name)
    return validate_points(
        points, name=name, min_points=min_points, max_points=max_points,
        check_degenerate=check_degenerate,
    )  # fmt: skip


def read_point_cloud(
    path: str | os.PathLike[str],
    min_points: int = 1,
    max_points: int | None = None,
    check_degenerate: bool = True,
) -> np.ndarray:
    """Reads a point cloud file into validated (N, 3) float64 points, format from the extension.

    The default min_points=1 only refuses empty clouds; callers that register
    tighten it. Raises FileNotFoundError or one of the PointCloudError subclasses.
    """
    path = Path(path)
    fmt = format_from_path(path)
    return decode_point_cloud(
        path.read_bytes(), fmt, name=path.name, min_points=min_points,
        max_points=max_points, check_degenerate=check_degenerate,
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

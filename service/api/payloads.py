"""From request payloads to validated (N, 3) float64 point arrays, through service.io.

JSON clouds come as rows or as base64 of little-endian float32/float64 with a shape; uploads
are files decoded by their extension (or an explicit format). Validation is service.io's
`validate_points`, under the server's limits.
"""

from __future__ import annotations

import base64
import binascii
from dataclasses import dataclass

import numpy as np

from service.io import (
    DepthCamera,
    decode_point_cloud,
    format_from_path,
    normalize_format,
    validate_points,
)
from service.io.errors import PointCloudDecodeError

from .schemas import EncodedPoints

ELEMENT_TYPES = {"float32": np.dtype("<f4"), "float64": np.dtype("<f8")}


@dataclass(frozen=True)
class CloudLimits:
    """Points per cloud this server accepts (raw points, before voxelisation)."""

    min_points: int
    max_points: int


def decode_encoded_points(cloud: EncodedPoints, name: str) -> np.ndarray:
    """The array of `cloud.shape` (rows, columns) behind the base64 text, in its element type."""
    try:
        raw = base64.b64decode(cloud.data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise PointCloudDecodeError(f"{name}.data is not valid base64 ({exc})") from exc
    dtype = ELEMENT_TYPES[cloud.dtype]
    rows, columns = cloud.shape
    needed = rows * columns * dtype.itemsize
    if len(raw) != needed:
        raise PointCloudDecodeError(f"{name}: shape {cloud.shape} of {cloud.dtype} needs {needed} bytes, "
                                    f"the base64 data holds {len(raw)}")
    return np.frombuffer(raw, dtype=dtype).reshape(rows, columns)


def points_from_json(cloud: list[list[float]] | EncodedPoints, name: str, limits: CloudLimits) -> np.ndarray:
    """A JSON cloud as validated (N, 3) float64 in the caller's units."""
    points = decode_encoded_points(cloud, name) if isinstance(cloud, EncodedPoints) else cloud
    return validate_points(points, name, min_points=limits.min_points, max_points=limits.max_points)


def points_from_upload(data: bytes, filename: str | None, file_format: str | None, name: str,
                       limits: CloudLimits, camera: DepthCamera | None = None) -> np.ndarray:
    """An uploaded file (any format of service.io) as validated (N, 3) float64 in its units.

    file_format: overrides the format the file name's extension gives. camera: the intrinsics
    and depth scale of a depth image (its points come out in metres).
    """
    label = f"{name} ({filename})" if filename else name
    fmt = normalize_format(file_format) if file_format else format_from_path(filename or label)
    return decode_point_cloud(data, fmt, name=label, min_points=limits.min_points, max_points=limits.max_points,
                              camera=camera)

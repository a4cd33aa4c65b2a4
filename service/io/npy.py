"""NumPy .npy arrays of points; pickled (object) data is never loaded.

The header is inspected before any data is read, and the array is then taken
straight from the buffer, so no code path can reach the unpickler: this is
stricter than np.load(allow_pickle=False) and is what makes .npy uploads safe.
"""

from __future__ import annotations

import io
import math

import numpy as np
from numpy.lib import format as npy_format

from .errors import InvalidPointCloudError, PointCloudDecodeError, UnsupportedFormatError

NPY_MAGIC = b"\x93NUMPY"
ZIP_MAGIC = b"PK\x03\x04"


def decode_npy(data: bytes, name: str = "<upload>") -> np.ndarray:
    """Decodes a .npy holding an (N, >=3) real array into (N, 3) float64.

    Columns beyond the third (normals, intensity) are dropped.

    Raises:
        PointCloudDecodeError: not an .npy, corrupt header, truncated data.
        UnsupportedFormatError: .npz archives, object (pickled) or structured arrays.
        InvalidPointCloudError: not 2-D, fewer than 3 columns, non-real dtype.
    """
    if not data:
        raise PointCloudDecodeError(f"{name}: file is empty (0 bytes)")
    if data.startswith(ZIP_MAGIC):
        raise UnsupportedFormatError(f"{name}: an .npz archive; send a single .npy array")
    if not data.startswith(NPY_MAGIC):
        raise PointCloudDecodeError(f"{name}: not an .npy file (no \\x93NUMPY magic)")
    shape, fortran_order, dtype, offset = _read_header(data, name)
    _check_array_kind(shape, dtype, name)
    count = math.prod(shape)  # Python integers: np.prod wraps around on a forged shape
    needed = count * dtype.itemsize
    if len(data) - offset < needed:
        raise PointCloudDecodeError(
            f"{name}: truncated .npy, shape {shape} of {dtype} needs {needed} bytes, "
            f"{len(data) - offset} present"
        )
    flat = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    array = flat.reshape(shape, order="F" if fortran_order else "C")
    return np.ascontiguousarray(array[:, :3], dtype=np.float64)


def _read_header(data: bytes, name: str) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """(shape, fortran_order, dtype, data offset) from the .npy header."""
    stream = io.BytesIO(data)
    try:
        version = npy_format.read_magic(stream)
        if version == (1, 0):
            shape, fortran_order, dtype = npy_format.read_array_header_1_0(stream)
        elif version == (2, 0):
            shape, fortran_order, dtype = npy_format.read_array_header_2_0(stream)
        else:
            # Version 3 exists only for non-Latin-1 field names, i.e. structured
            # arrays, which are refused anyway.
            raise UnsupportedFormatError(f"{name}: .npy format version {version} is not supported")
    except (ValueError, EOFError, SyntaxError) as exc:
        raise PointCloudDecodeError(f"{name}: corrupt .npy header ({exc})") from exc
    return tuple(shape), bool(fortran_order), np.dtype(dtype), stream.tell()


def _check_array_kind(shape: tuple[int, ...], dtype: np.dtype, name: str) -> None:
    if dtype.hasobject:
        raise UnsupportedFormatError(
            f"{name}: .npy holds Python objects (pickled data), which are never loaded; "
            "save a float array instead"
        )
    if dtype.names is not None:
        raise UnsupportedFormatError(
            f"{name}: .npy holds a structured array (fields {', '.join(dtype.names)}); "
            "save an (N, 3) float array instead"
        )
    if dtype.kind not in "iuf":
        raise InvalidPointCloudError(f"{name}: .npy dtype {dtype} is not a real number type")
    if len(shape) != 2 or shape[1] < 3:
        raise InvalidPointCloudError(
            f"{name}: .npy array has shape {shape}, expected (N, 3) or (N, >=3)"
        )


def encode_npy(points: np.ndarray, dtype: type = np.float64) -> bytes:
    """Encodes (N, 3) points as .npy bytes (float64 by default: lossless)."""
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(points, dtype=dtype).reshape(-1, 3), allow_pickle=False)
    return buffer.getvalue()

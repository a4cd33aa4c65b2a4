"""E57 (ASTM E2807) scans through pye57 (libE57Format): point records only.

Every scan (Data3D entry) of the file is read in float64 and brought into the file's common
frame by its pose (rotation, then translation: how E57 georeferences a scanner's local
coordinates), and the scans are concatenated. Spherical scans are converted to Cartesian by
pye57. Points whose invalid state is set (no return, direction only) are dropped. Images,
intensity and colour are not read. As for LAS, nothing is shifted: the points are in the file's
frame and unit (metres in E57).

libE57Format reads files, not bytes, so an upload is written to a temporary file first.
pye57 is the optional `e57` extra (also in `formats`); without it a typed error names it.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import FormatLibraryMissingError, InvalidPointCloudError, PointCloudDecodeError

E57_EXTRA = "pip install 'amr-registration[e57]' (or the [formats] extra, every optional format)"


def _pye57():
    try:
        import pye57
    except ImportError:
        raise FormatLibraryMissingError(f"reading E57 needs pye57: {E57_EXTRA}") from None
    return pye57


def read_e57_file(path: str | os.PathLike[str], name: str | None = None,
                  max_points: int | None = None) -> np.ndarray:
    """An E57 file -> (N, 3) float64 points of all its scans in the file's frame (metres).

    The scans' declared point counts are checked against max_points before any is read.
    Raises FormatLibraryMissingError (no pye57), PointCloudDecodeError, InvalidPointCloudError
    (too many points).
    """
    pye57 = _pye57()
    name = name or Path(path).name
    try:
        e57 = pye57.E57(str(path), mode="r")
    except MemoryError:
        raise
    except Exception as exc:  # libE57Format raises its own E57Exception, RuntimeError or ValueError
        raise PointCloudDecodeError(f"{name}: not a readable E57 file ({_first_line(exc)})") from None
    try:
        counts = [int(e57.get_header(index).point_count) for index in range(e57.scan_count)]
        if not counts:
            raise PointCloudDecodeError(f"{name}: the E57 file holds no scan")
        if max_points is not None and sum(counts) > max_points:
            raise InvalidPointCloudError(f"{name}: {sum(counts)} points exceed the limit of {max_points} "
                                         "(declared by the E57 scans)")
        scans = []
        for index in range(e57.scan_count):
            fields = e57.read_scan(index, ignore_missing_fields=True, transform=True)
            scans.append(np.stack([np.asarray(fields[axis], dtype=np.float64)
                                   for axis in ("cartesianX", "cartesianY", "cartesianZ")], axis=1))
    except (PointCloudDecodeError, InvalidPointCloudError, MemoryError):
        raise
    except Exception as exc:  # the library's errors for a corrupt body, a missing field, a bad pose
        raise PointCloudDecodeError(f"{name}: corrupt E57 data ({_first_line(exc)})") from None
    finally:
        e57.close()
    return np.concatenate(scans)


def decode_e57(data: bytes, name: str = "<upload>", max_points: int | None = None) -> np.ndarray:
    """An E57 file's bytes (an upload) -> (N, 3) float64, through a temporary file."""
    _pye57()  # a missing library is said before anything is written
    with tempfile.NamedTemporaryFile(suffix=".e57") as temporary:
        temporary.write(data)
        temporary.flush()
        return read_e57_file(temporary.name, name, max_points)


def _first_line(exc: BaseException) -> str:
    # libE57Format's messages run to a debug dump over several lines
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__

"""LAS and LAZ (ASPRS lidar) point records through laspy, LAZ decompressed by its lazrs backend.

Only the point records' X, Y, Z are read: each is an int32 that the header's scale and offset
turn into coordinates (x = X * scale_x + offset_x), computed here in float64, so georeferenced
coordinates (UTM eastings of 5e5 m, northings of 5e6 m at millimetre scales) keep every digit.
Nothing is shifted: the points are in the file's own coordinate reference system and unit (see
"Coordinate frames" in docs/API.md for why large coordinates need no shift here). VLRs, EVLRs,
waveform packets and the other point dimensions (intensity, classification, GPS time) are skipped.

laspy and lazrs are the optional `las` extra (also in `formats`); without them a typed error names it.
"""

from __future__ import annotations

import io

import numpy as np

from .errors import FormatLibraryMissingError, InvalidPointCloudError, PointCloudDecodeError

LAS_EXTRA = "pip install 'amr-registration[las]' (or the [formats] extra, every optional format)"


def _laspy():
    try:
        import laspy
    except ImportError:
        raise FormatLibraryMissingError(f"reading LAS/LAZ needs laspy and lazrs: {LAS_EXTRA}") from None
    return laspy


def decode_las(data: bytes, name: str = "<upload>", max_points: int | None = None) -> np.ndarray:
    """A LAS or LAZ file's bytes -> (N, 3) float64 scaled and offset coordinates, in the file's unit.

    The header's point count is checked against max_points before any record is read.
    Raises FormatLibraryMissingError (no laspy, or no lazrs for a LAZ), PointCloudDecodeError,
    InvalidPointCloudError (too many points).
    """
    laspy = _laspy()
    is_compressed = False
    try:
        with laspy.open(io.BytesIO(data), laz_backend=laspy.LazBackend.Lazrs) as reader:
            header = reader.header
            is_compressed = header.are_points_compressed
            count = int(header.point_count)
            if max_points is not None and count > max_points:
                raise InvalidPointCloudError(f"{name}: {count} points exceed the limit of {max_points} (declared "
                                             "in the LAS header)")
            records = reader.read_points(count)
            points = np.stack([np.asarray(records.x, dtype=np.float64), np.asarray(records.y, dtype=np.float64),
                               np.asarray(records.z, dtype=np.float64)], axis=1)
    except (PointCloudDecodeError, InvalidPointCloudError):
        raise
    except laspy.errors.LaspyException as exc:
        if "backend" in str(exc).lower() and is_compressed:
            raise FormatLibraryMissingError(f"{name}: decompressing LAZ needs lazrs: {LAS_EXTRA}") from None
        raise PointCloudDecodeError(f"{name}: not a readable LAS/LAZ file ({exc})") from None
    except (RuntimeError, ValueError, OSError, EOFError) as exc:
        # lazrs reports a truncated or corrupt chunk as a RuntimeError subclass
        raise PointCloudDecodeError(f"{name}: corrupt or truncated LAS/LAZ data ({exc})") from None
    if len(points) != count:
        raise PointCloudDecodeError(f"{name}: the LAS header declares {count} points, the file holds {len(points)}")
    return points

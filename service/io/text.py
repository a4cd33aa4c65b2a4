"""Plain-text point tables (.xyz, .txt, .csv): one point per line, x y z first."""

from __future__ import annotations

import io
import warnings

import numpy as np

from .errors import InvalidPointCloudError, PointCloudDecodeError


def decode_xyz(data: bytes, name: str = "<upload>") -> np.ndarray:
    """Decodes a text table into (N, 3) float64 points, in file units.

    Columns are separated by whitespace or by commas (decided from the first
    data line); only the first three are read, so "x y z r g b" or
    "x,y,z,intensity" work. `#` starts a comment anywhere on a line. A first
    data line that is not numeric is taken as a column header ("x,y,z") and skipped.

    Raises:
        PointCloudDecodeError: empty file, not text, or a non-numeric value.
        InvalidPointCloudError: fewer than three columns.
    """
    if not data:
        raise PointCloudDecodeError(f"{name}: file is empty (0 bytes)")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PointCloudDecodeError(
            f"{name}: not a text file (byte {exc.start} is not UTF-8)"
        ) from exc
    first = _first_data_line(text)
    if first is None:
        return np.empty((0, 3), dtype=np.float64)
    line_index, line = first
    delimiter = "," if "," in line else None
    fields = _split(line, delimiter)
    skip_rows = 0
    if not _all_numbers(fields):
        # A header row; the table proper starts on the next line.
        skip_rows = line_index + 1
    elif len(fields) < 3:
        raise InvalidPointCloudError(
            f"{name}: line {line_index + 1} has {len(fields)} columns, x y z needs at least 3"
        )
    try:
        with warnings.catch_warnings():
            # A table of comments only is "no points", reported by validation.
            warnings.simplefilter("ignore", UserWarning)
            values = np.loadtxt(
                io.StringIO(text),
                delimiter=delimiter,
                comments="#",
                usecols=(0, 1, 2),
                skiprows=skip_rows,
                ndmin=2,
                dtype=np.float64,
            )
    except ValueError as exc:
        raise PointCloudDecodeError(f"{name}: cannot parse the point table: {exc}") from exc
    return values.reshape(-1, 3)


def _first_data_line(text: str) -> tuple[int, str] | None:
    """(0-based line index, line without comment) of the first non-blank line, or None."""
    for index, raw in enumerate(io.StringIO(text)):
        line = raw.split("#", 1)[0].strip()
        if line:
            return index, line
    return None


def _split(line: str, delimiter: str | None) -> list[str]:
    return [field.strip() for field in line.split(delimiter)]


def _all_numbers(fields: list[str]) -> bool:
    try:
        [float(field) for field in fields]
    except ValueError:
        return False
    return True


def format_rows(points: np.ndarray, fmt: str) -> bytes:
    """Formats (N, C) values as text rows, columns separated by one space.

    fmt is a %-format for one value, e.g. "%.9g" (round-trips float32) or
    "%.17g" (round-trips float64).
    """
    if len(points) == 0:
        return b""
    row = " ".join([fmt] * points.shape[1]) + "\n"
    return ((row * len(points)) % tuple(points.ravel().tolist())).encode("ascii")


def encode_xyz(points: np.ndarray) -> bytes:
    """Encodes (N, 3) points as "x y z" lines at full float64 precision."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return format_rows(points, "%.17g")

"""Plain-text point tables (.xyz, .txt, .csv): one point per line, x y z first."""

from __future__ import annotations

import io
import warnings

import numpy as np

from .errors import InvalidPointCloudError, PointCloudDecodeError

# Text parsed per np.loadtxt call. Each call holds the GIL (about 15 ms per MiB), so a large
# upload parsed in a worker thread still lets the server's event loop run between blocks, and
# the transient memory is a block's, not the file's.
BLOCK_BYTES = 1 << 20
NEWLINE = 0x0A


def decode_xyz(data: bytes, name: str = "<upload>", max_points: int | None = None) -> np.ndarray:
    """Decodes a text table into (N, 3) float64 points, in file units; reading stops with
    InvalidPointCloudError at the first row past max_points.

    Columns are separated by whitespace or by commas (decided from the first
    data line); only the first three are read, so "x y z r g b" or
    "x,y,z,intensity" work. `#` starts a comment anywhere on a line. A first
    data line that is not numeric is taken as a column header ("x,y,z") and skipped.

    Raises:
        PointCloudDecodeError: empty file, not text, or a non-numeric value.
        InvalidPointCloudError: fewer than three columns, more than max_points rows.
    """
    if not data:
        raise PointCloudDecodeError(f"{name}: file is empty (0 bytes)")
    first = _first_data_line(data, name)
    if first is None:
        return np.empty((0, 3), dtype=np.float64)
    line_index, line_start, line = first
    delimiter = "," if "," in line else None
    fields = _split(line, delimiter)
    if not _all_numbers(fields):
        # A header row; the table proper starts on the next line.
        line_end = data.find(b"\n", line_start)
        line_start = len(data) if line_end < 0 else line_end + 1
    elif len(fields) < 3:
        raise InvalidPointCloudError(
            f"{name}: line {line_index + 1} has {len(fields)} columns, x y z needs at least 3"
        )
    points, _ = read_text_rows(data, line_start, name, columns=(0, 1, 2), delimiter=delimiter,
                               comments="#", max_rows=max_points)  # fmt: skip
    return points


def read_text_rows(
    data: bytes,
    start: int,
    name: str,
    columns: tuple[int, ...],
    lines: int | None = None,
    width: int | None = None,
    delimiter: str | None = None,
    comments: str | None = None,
    max_rows: int | None = None,
) -> tuple[np.ndarray, int]:
    """Parses rows of numbers from data[start:], BLOCK_BYTES of text at a time.

    Args:
        columns: which values of each row to keep (0-based).
        lines: read exactly this many lines (ASCII PLY/PCD: one element per line), else to the end.
        width: every row must hold exactly this many values (None: at least max(columns) + 1).
        delimiter, comments: as np.loadtxt's (None: whitespace; no comments).
        max_rows: refuse more rows than this, as soon as a block passes it.

    Returns:
        (R, len(columns)) float64 rows (blank and comment lines are no rows) and the offset of
        the first byte after the lines read.

    Raises:
        PointCloudDecodeError: not UTF-8, a non-number, a row of the wrong width, a line
            longer than BLOCK_BYTES.
        InvalidPointCloudError: more than max_rows rows.
    """
    blocks: list[np.ndarray] = []
    rows = taken = 0
    position = start
    while position < len(data) and (lines is None or taken < lines):
        end, block_lines = _block_end(data, position, None if lines is None else lines - taken, name)
        try:
            text = data[position:end].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise PointCloudDecodeError(
                f"{name}: not a text file (byte {position + exc.start} is not UTF-8)"
            ) from exc
        # a fixed width is checked on every value of the row; otherwise only `columns` are read
        block = _load_block(text, name, delimiter, comments, columns if width is None else None)
        if width is not None and len(block):
            if block.shape[1] != width:
                raise PointCloudDecodeError(
                    f"{name}: rows should have {width} values each, found {block.shape[1]} near byte "
                    f"{position}"
                )
            block = block[:, list(columns)]
        rows += len(block)
        if max_rows is not None and rows > max_rows:
            raise InvalidPointCloudError(
                f"{name}: more than {max_rows} points exceed the limit of {max_rows} "
                f"(stopped reading near byte {end})"
            )
        if len(block):
            blocks.append(block)
        taken += block_lines
        position = end
    if not blocks:
        return np.empty((0, len(columns)), dtype=np.float64), position
    return (np.concatenate(blocks) if len(blocks) > 1 else blocks[0]), position


def skip_lines(data: bytes, start: int, count: int, name: str) -> int:
    """The offset just after `count` more lines from `start` (len(data) when fewer are left),
    found BLOCK_BYTES at a time."""
    position = start
    while count and position < len(data):
        position, found = _block_end(data, position, count, name)
        count -= found
    return position


def trailing_text(data: bytes, start: int) -> bool:
    """Whether anything but whitespace follows `start` (looked for in the next BLOCK_BYTES: a
    longer tail is not whitespace that a writer left)."""
    return len(data) - start > BLOCK_BYTES or bool(data[start : start + BLOCK_BYTES].strip())


def _block_end(data: bytes, position: int, lines_wanted: int | None, name: str) -> tuple[int, int]:
    """(end offset, lines) of the next block from `position`: whole lines, at most
    BLOCK_BYTES, at most lines_wanted lines; the last line of the data may lack its newline."""
    end = min(position + BLOCK_BYTES, len(data))
    window = np.frombuffer(data, dtype=np.uint8, count=end - position, offset=position)
    newlines = np.flatnonzero(window == NEWLINE)
    if lines_wanted is not None and len(newlines) >= lines_wanted:
        return position + int(newlines[lines_wanted - 1]) + 1, lines_wanted
    if end == len(data):
        unterminated = 1 if data[end - 1] != NEWLINE else 0
        return end, len(newlines) + unterminated
    if not len(newlines):
        raise PointCloudDecodeError(
            f"{name}: a line at byte {position} is longer than {BLOCK_BYTES} bytes"
        )
    return position + int(newlines[-1]) + 1, len(newlines)


def _load_block(
    text: str, name: str, delimiter: str | None, comments: str | None, usecols: tuple[int, ...] | None
) -> np.ndarray:
    """A block of text lines as a 2-D float64 array (0 rows when it has no data lines)."""
    try:
        with warnings.catch_warnings():
            # a block of comments or blank lines only is no rows, not a problem
            warnings.simplefilter("ignore", UserWarning)
            values = np.loadtxt(io.StringIO(text), delimiter=delimiter, comments=comments,
                                usecols=usecols, ndmin=2, dtype=np.float64)  # fmt: skip
    except ValueError as exc:
        raise PointCloudDecodeError(f"{name}: cannot parse the point table: {exc}") from exc
    return values


def _first_data_line(data: bytes, name: str) -> tuple[int, int, str] | None:
    """(0-based line index, byte offset, line without comment) of the first non-blank line, or
    None; it must start within the first BLOCK_BYTES (a longer preamble is not a point table)."""
    offset = 0
    for index, raw in enumerate(io.BytesIO(data[:BLOCK_BYTES])):
        try:
            line = raw.decode("utf-8").split("#", 1)[0].strip()
        except UnicodeDecodeError as exc:
            raise PointCloudDecodeError(
                f"{name}: not a text file (byte {offset + exc.start} is not UTF-8)"
            ) from exc
        if line:
            return index, offset, line
        offset += len(raw)
    if len(data) > BLOCK_BYTES:
        raise PointCloudDecodeError(f"{name}: no point row in the first {BLOCK_BYTES} bytes")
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

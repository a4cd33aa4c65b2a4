"""PCD (Point Cloud Library) reading and writing: numpy, and python-lzf for LZF where installed.

Reads DATA ascii, binary and binary_compressed (LZF, see amr.io.compression), any
field layout: x, y, z are picked out of FIELDS wherever they are, other
fields (intensity, rgb, padding "_") are skipped.

NaN rows are dropped: PCL writes a point with NaN coordinates for "no return"
(organised clouds keep one slot per beam and pixel), so such a row is a hole
in the sensor image, not a corrupt value. Infinite values are not a PCL
convention and are left for validation to reject.

VIEWPOINT is not applied: PCL stores it beside the points, never baked in,
and the points stay in the frame they were written in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .compression import lzf_decompress_exact
from .errors import InvalidPointCloudError, PointCloudDecodeError, UnsupportedFormatError
from .text import format_rows, read_text_rows, trailing_text

MAX_HEADER_BYTES = 1 << 16
PCD_TYPES = {("F", 4), ("F", 8), ("I", 1), ("I", 2), ("I", 4), ("I", 8),
             ("U", 1), ("U", 2), ("U", 4), ("U", 8)}  # fmt: skip
DATA_KINDS = ("ascii", "binary", "binary_compressed")


@dataclass(frozen=True)
class PcdHeader:
    fields: tuple[str, ...]
    sizes: tuple[int, ...]
    types: tuple[str, ...]  # "F" float, "I" signed int, "U" unsigned int
    counts: tuple[int, ...]
    width: int
    height: int
    points: int
    data: str  # one of DATA_KINDS
    body_offset: int  # first byte after the DATA line

    def numpy_type(self, index: int) -> str:
        """Little-endian numpy type code of field `index`, e.g. "<f4"."""
        kind = {"F": "f", "I": "i", "U": "u"}[self.types[index]]
        return f"<{kind}{self.sizes[index]}"

    def column(self, field: str) -> int:
        """Index of the first scalar of `field` in a flattened row."""
        index = self.fields.index(field)
        return sum(self.counts[:index])


def decode_pcd(data: bytes, name: str = "<upload>", max_points: int | None = None) -> np.ndarray:
    """Decodes PCD bytes into (N, 3) float64 points, NaN ("no return") rows dropped. A header that
    declares more than max_points points is refused before anything is decompressed or allocated
    (a small binary_compressed file can declare gigabytes).

    N may be less than the header's POINTS because of the dropped NaN rows.

    Raises:
        PointCloudDecodeError: bad header, truncated or corrupt body.
        UnsupportedFormatError: an unknown DATA encoding.
    """
    header = parse_pcd_header(data, name)
    if max_points is not None and header.points > max_points:
        raise InvalidPointCloudError(
            f"{name}: {header.points} points exceed the limit of {max_points} (declared in the header)")
    if header.data == "ascii":
        xyz = _decode_ascii(data, header, name)
    elif header.data == "binary":
        xyz = _decode_binary(data, header, name)
    else:
        xyz = _decode_compressed(data, header, name)
    return xyz[~np.isnan(xyz).any(axis=1)]


def parse_pcd_header(data: bytes, name: str = "<upload>") -> PcdHeader:
    """Parses header lines up to and including DATA."""
    if not data:
        raise PointCloudDecodeError(f"{name}: file is empty (0 bytes)")
    entries: dict[str, list[str]] = {}
    offset = 0
    while True:
        newline = data.find(b"\n", offset, MAX_HEADER_BYTES)
        if newline < 0:
            raise PointCloudDecodeError(
                f"{name}: no PCD 'DATA' line in the first {min(len(data), MAX_HEADER_BYTES)} bytes"
            )
        line = data[offset:newline].decode("ascii", errors="replace").split("#", 1)[0]
        offset = newline + 1
        words = line.split()
        if not words:
            continue
        entries[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            return _build_header(entries, offset, name)


def _build_header(entries: dict[str, list[str]], body_offset: int, name: str) -> PcdHeader:
    # Very old files call the field list COLUMNS.
    fields = entries.get("FIELDS") or entries.get("COLUMNS")
    if not fields:
        raise PointCloudDecodeError(f"{name}: PCD header has no FIELDS line")
    n = len(fields)
    sizes = _ints(entries, "SIZE", n, name)
    types = tuple(t.upper() for t in entries.get("TYPE", []))
    if len(types) != n:
        raise PointCloudDecodeError(f"{name}: PCD TYPE should list {n} types, got {len(types)}")
    counts = _ints(entries, "COUNT", n, name) if "COUNT" in entries else (1,) * n
    for field, size, kind in zip(fields, sizes, types, strict=True):
        if (kind, size) not in PCD_TYPES:
            raise PointCloudDecodeError(
                f"{name}: PCD field '{field}' has bad TYPE {kind} SIZE {size}"
            )
    missing = [axis for axis in "xyz" if axis not in fields]
    if missing:
        raise PointCloudDecodeError(f"{name}: PCD has no {', '.join(missing)} field")
    width = _single_int(entries, "WIDTH", name)
    height = _single_int(entries, "HEIGHT", name, default=1)
    points = _single_int(entries, "POINTS", name, default=width * height)
    kind = entries["DATA"][0].lower() if entries["DATA"] else ""
    if kind not in DATA_KINDS:
        raise UnsupportedFormatError(
            f"{name}: PCD 'DATA {kind}' is not supported, expected one of {', '.join(DATA_KINDS)}"
        )
    return PcdHeader(
        fields=tuple(fields), sizes=sizes, types=types, counts=counts, width=width,
        height=height, points=points, data=kind, body_offset=body_offset,
    )  # fmt: skip


def _ints(entries: dict[str, list[str]], key: str, n: int, name: str) -> tuple[int, ...]:
    words = entries.get(key, [])
    try:
        values = tuple(int(w) for w in words)
    except ValueError:
        values = ()
    if len(values) != n or any(v < 1 for v in values):
        raise PointCloudDecodeError(
            f"{name}: PCD {key} should list {n} positive integers, got '{' '.join(words)}'"
        )
    return values


def _single_int(
    entries: dict[str, list[str]], key: str, name: str, default: int | None = None
) -> int:
    if key not in entries and default is not None:
        return default
    words = entries.get(key, [])
    try:
        value = int(words[0]) if len(words) == 1 else -1
    except ValueError:
        value = -1
    if value < 0:
        raise PointCloudDecodeError(
            f"{name}: PCD {key} should be one integer >= 0, got '{' '.join(words)}'"
        )
    return value


def _record_dtype(header: PcdHeader) -> np.dtype:
    """Packed structured dtype of one binary point record."""
    fields = []
    for index, field in enumerate(header.fields):
        # PCL pads with repeated "_" fields; positional names keep the dtype valid.
        taken = any(existing == field for existing, *_ in fields)
        label = field if field in ("x", "y", "z") and not taken else f"_{index}"
        shape = (header.counts[index],) if header.counts[index] > 1 else ()
        fields.append((label, header.numpy_type(index), shape))
    return np.dtype(fields)


def _decode_binary(data: bytes, header: PcdHeader, name: str) -> np.ndarray:
    dtype = _record_dtype(header)
    needed = header.points * dtype.itemsize
    available = len(data) - header.body_offset
    if available < needed:
        raise PointCloudDecodeError(
            f"{name}: truncated binary PCD, {header.points} points need {needed} bytes, "
            f"{available} bytes present"
        )
    records = np.frombuffer(data, dtype=dtype, count=header.points, offset=header.body_offset)
    # A field with COUNT > 1 is a sub-array; its first scalar is the coordinate.
    return np.stack(
        [records[axis].reshape(header.points, -1)[:, 0].astype(np.float64) for axis in "xyz"],
        axis=1,
    )


def _decode_ascii(data: bytes, header: PcdHeader, name: str) -> np.ndarray:
    # one point per line, as PCL writes it
    n_columns = sum(header.counts)
    columns = tuple(header.column(axis) for axis in "xyz")
    points, end = read_text_rows(
        data, header.body_offset, name, columns, lines=header.points, width=n_columns
    )
    if len(points) != header.points or trailing_text(data, end):
        raise PointCloudDecodeError(
            f"{name}: ASCII PCD should hold {header.points} points x {n_columns} values, "
            f"found {len(points)} rows{' and more text after them' if trailing_text(data, end) else ''}"
        )
    return points


def _decode_compressed(data: bytes, header: PcdHeader, name: str) -> np.ndarray:
    start = header.body_offset + 8
    if len(data) < start:
        raise PointCloudDecodeError(f"{name}: binary_compressed PCD ends before its size words")
    compressed_size, raw_size = (
        int(v) for v in np.frombuffer(data, dtype="<u4", count=2, offset=header.body_offset)
    )
    if len(data) - start < compressed_size:
        raise PointCloudDecodeError(
            f"{name}: truncated binary_compressed PCD, {compressed_size} compressed bytes "
            f"declared, {len(data) - start} present"
        )
    expected = header.points * sum(s * c for s, c in zip(header.sizes, header.counts, strict=True))
    if raw_size != expected:
        raise PointCloudDecodeError(
            f"{name}: binary_compressed PCD declares {raw_size} raw bytes, "
            f"{header.points} points need {expected}"
        )
    raw = lzf_decompress_exact(data[start : start + compressed_size], raw_size, name)
    # Compressed PCD stores field after field (all x, then all y, ...), which
    # compresses better than interleaved records.
    columns = []
    for axis in "xyz":
        index = header.fields.index(axis)
        offset = header.points * sum(
            s * c for s, c in zip(header.sizes[:index], header.counts[:index], strict=True)
        )
        values = np.frombuffer(
            raw,
            dtype=header.numpy_type(index),
            count=header.points * header.counts[index],
            offset=offset,
        )
        columns.append(values.reshape(header.points, -1)[:, 0].astype(np.float64))
    return np.stack(columns, axis=1)


def lzf_decompress(source: bytes, raw_size: int, name: str = "<upload>") -> bytes:
    """Decompresses an LZF stream (as in liblzf, used by PCL) of known output size.

    The stream is a sequence of chunks, each led by a control byte: below 32,
    a run of (byte + 1) literal bytes follows; otherwise the top 3 bits give a
    back-reference length (7 = extended by the next byte) and the low 5 bits
    with the next byte an offset into the output already produced.
    One Python step per chunk, not per byte.
    """
    out = bytearray()
    position = 0
    end = len(source)
    try:
        while position < end:
            control = source[position]
            position += 1
            if control < 32:
                run = control + 1
                if position + run > end:
                    raise IndexError
                out += source[position : position + run]
                position += run
                continue
            length = control >> 5
            if length == 7:
                length += source[position]
                position += 1
            length += 2
            distance = ((control & 0x1F) << 8) + source[position] + 1
            position += 1
            start = len(out) - distance
            if start < 0:
                raise PointCloudDecodeError(f"{name}: corrupt LZF data (reference before start)")
            if distance >= length:
                out += out[start : start + length]
            else:
                # An overlapping reference repeats the last `distance` bytes.
                pattern = bytes(out[start:])
                repeats, rest = divmod(length, distance)
                out += pattern * repeats + pattern[:rest]
            if len(out) > raw_size:
                break
    except IndexError as exc:
        raise PointCloudDecodeError(f"{name}: corrupt or truncated LZF data") from exc
    if len(out) != raw_size:
        raise PointCloudDecodeError(
            f"{name}: LZF data decompressed to {len(out)} bytes, {raw_size} expected"
        )
    return bytes(out)


def encode_pcd(points: np.ndarray, data: str = "binary") -> bytes:
    """Encodes (N, 3) points as an unorganised PCD, DATA binary or ascii.

    binary stores float32 (what PCL tools expect); ascii stores float64 at
    17 significant digits, lossless.
    """
    if data not in ("ascii", "binary"):
        raise ValueError(f"PCD writing supports DATA ascii or binary, not '{data}'")
    text = data == "ascii"
    points = np.asarray(points, dtype=np.float64 if text else np.float32).reshape(-1, 3)
    size = 8 if text else 4
    n = len(points)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS x y z\nSIZE {size} {size} {size}\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode("ascii")
    if text:
        return header + format_rows(points, "%.17g")
    return header + points.astype("<f4").tobytes()

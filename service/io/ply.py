"""PLY (Stanford polygon file) reading and writing, numpy only.

Only the `vertex` element's x, y, z are read. Elements before it are skipped
by size; elements after it are never parsed, so a face list or the raw
`range_grid` of the Stanford scans costs nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InvalidPointCloudError, PointCloudDecodeError, UnsupportedFormatError
from .text import format_rows, read_text_rows, skip_lines

# A real header is a few KB; refusing to look further keeps a garbage upload
# from making us scan megabytes for "end_header".
MAX_HEADER_BYTES = 1 << 20

PLY_TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1",
    "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4",
    "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}  # fmt: skip

ENCODINGS = ("ascii", "binary_little_endian", "binary_big_endian")


@dataclass(frozen=True)
class PlyProperty:
    """One property of an element; list properties have a count type."""

    name: str
    dtype: str  # numpy type code without byte order, e.g. "f4"
    count_dtype: str | None = None  # set only for list properties

    @property
    def is_list(self) -> bool:
        return self.count_dtype is not None


@dataclass(frozen=True)
class PlyElement:
    name: str
    count: int
    properties: tuple[PlyProperty, ...]

    @property
    def has_list(self) -> bool:
        return any(p.is_list for p in self.properties)


@dataclass(frozen=True)
class PlyHeader:
    encoding: str
    elements: tuple[PlyElement, ...]
    body_offset: int  # byte offset of the first byte after "end_header\n"


def decode_ply(data: bytes, name: str = "<upload>", max_points: int | None = None) -> np.ndarray:
    """Decodes PLY bytes into the vertex positions, (N, 3) float64, in file units; a header that
    declares more than max_points vertices is refused before its body is read.

    Raises:
        PointCloudDecodeError: not a PLY file, bad header, truncated body.
        UnsupportedFormatError: a layout this reader does not handle (list
            properties in or, for binary files, before the vertex element).
    """
    header = parse_ply_header(data, name)
    vertex_index, vertex = _find_vertex_element(header, name)
    # every record takes at least one byte, so a count above the body's size is a lie: refuse it
    # before any allocation or split is sized from it
    body = len(data) - header.body_offset
    if vertex.count > body:
        raise PointCloudDecodeError(
            f"{name}: the header declares {vertex.count} vertices, more than the {body} bytes after it can hold"
        )
    if max_points is not None and vertex.count > max_points:
        raise InvalidPointCloudError(
            f"{name}: {vertex.count} points exceed the limit of {max_points} (declared in the header)")
    if vertex.has_list:
        raise UnsupportedFormatError(
            f"{name}: the vertex element has list properties, which this reader does not support"
        )
    if header.encoding == "ascii":
        return _decode_ascii_vertices(data, header, vertex_index, name)
    return _decode_binary_vertices(data, header, vertex_index, name)


def parse_ply_header(data: bytes, name: str = "<upload>") -> PlyHeader:
    """Parses the header; the body offset points just past the end_header line."""
    if not data:
        raise PointCloudDecodeError(f"{name}: file is empty (0 bytes)")
    if not data.startswith(b"ply"):
        raise PointCloudDecodeError(f"{name}: not a PLY file (does not start with 'ply')")
    end = data.find(b"end_header", 0, MAX_HEADER_BYTES)
    if end < 0:
        raise PointCloudDecodeError(
            f"{name}: PLY header has no 'end_header' in the first {MAX_HEADER_BYTES} bytes"
        )
    newline = data.find(b"\n", end)
    if newline < 0:
        raise PointCloudDecodeError(f"{name}: PLY file ends right after 'end_header'")
    lines = data[:end].decode("ascii", errors="replace").splitlines()[1:]
    encoding, elements = _parse_header_lines(lines, name)
    return PlyHeader(encoding=encoding, elements=elements, body_offset=newline + 1)


def _parse_header_lines(lines: list[str], name: str) -> tuple[str, tuple[PlyElement, ...]]:
    encoding = None
    elements: list[PlyElement] = []
    current: tuple[str, int, list[PlyProperty]] | None = None
    for number, line in enumerate(lines, start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        keyword = words[0]
        if keyword == "format":
            if len(words) < 2 or words[1] not in ENCODINGS:
                raise PointCloudDecodeError(f"{name}: header line {number}: bad format '{line}'")
            encoding = words[1]
        elif keyword == "element":
            if current is not None:
                elements.append(PlyElement(current[0], current[1], tuple(current[2])))
            current = (
                _element_name(words, line, number, name),
                _element_count(words, line, number, name),
                [],
            )
        elif keyword == "property":
            if current is None:
                raise PointCloudDecodeError(
                    f"{name}: header line {number}: property before any element"
                )
            current[2].append(_parse_property(words, line, number, name))
        else:
            raise PointCloudDecodeError(f"{name}: header line {number}: unknown keyword '{line}'")
    if current is not None:
        elements.append(PlyElement(current[0], current[1], tuple(current[2])))
    if encoding is None:
        raise PointCloudDecodeError(f"{name}: PLY header has no 'format' line")
    return encoding, tuple(elements)


def _element_name(words: list[str], line: str, number: int, name: str) -> str:
    if len(words) != 3:
        raise PointCloudDecodeError(f"{name}: header line {number}: bad element '{line}'")
    return words[1]


def _element_count(words: list[str], line: str, number: int, name: str) -> int:
    try:
        count = int(words[2])
    except ValueError:
        count = -1
    if count < 0:
        raise PointCloudDecodeError(f"{name}: header line {number}: bad element count '{line}'")
    return count


def _parse_property(words: list[str], line: str, number: int, name: str) -> PlyProperty:
    def numpy_type(word: str) -> str:
        if word not in PLY_TYPES:
            raise PointCloudDecodeError(
                f"{name}: header line {number}: unknown property type '{word}'"
            )
        return PLY_TYPES[word]

    if len(words) == 5 and words[1] == "list":
        return PlyProperty(words[4], numpy_type(words[3]), count_dtype=numpy_type(words[2]))
    if len(words) == 3:
        return PlyProperty(words[2], numpy_type(words[1]))
    raise PointCloudDecodeError(f"{name}: header line {number}: bad property '{line}'")


def _find_vertex_element(header: PlyHeader, name: str) -> tuple[int, PlyElement]:
    for index, element in enumerate(header.elements):
        if element.name == "vertex":
            present = {p.name for p in element.properties}
            missing = [axis for axis in "xyz" if axis not in present]
            if missing:
                raise PointCloudDecodeError(
                    f"{name}: the vertex element has no {', '.join(missing)} property"
                )
            return index, element
    raise PointCloudDecodeError(f"{name}: PLY file has no 'vertex' element")


def _decode_ascii_vertices(
    data: bytes, header: PlyHeader, vertex_index: int, name: str
) -> np.ndarray:
    # In ASCII PLY every element instance is one line, whatever its lists,
    # so skipping earlier elements is skipping lines; whatever follows the
    # vertices is never read.
    skip = sum(e.count for e in header.elements[:vertex_index])
    vertex = header.elements[vertex_index]
    start = skip_lines(data, header.body_offset, skip, name)
    names = [p.name for p in vertex.properties]
    columns = tuple(names.index(axis) for axis in "xyz")
    points, _ = read_text_rows(data, start, name, columns, lines=vertex.count, width=len(names))
    if len(points) != vertex.count:
        raise PointCloudDecodeError(
            f"{name}: truncated ASCII PLY, {vertex.count} vertices declared, "
            f"{len(points)} vertex lines present"
        )
    return points


def _decode_binary_vertices(
    data: bytes, header: PlyHeader, vertex_index: int, name: str
) -> np.ndarray:
    byte_order = "<" if header.encoding == "binary_little_endian" else ">"
    offset = header.body_offset
    for element in header.elements[:vertex_index]:
        if element.has_list:
            raise UnsupportedFormatError(
                f"{name}: binary PLY element '{element.name}' with list properties comes "
                "before the vertex element; its size is unknown without parsing every row, "
                "which this reader does not do"
            )
        offset += element.count * _element_dtype(element, byte_order).itemsize
    vertex = header.elements[vertex_index]
    dtype = _element_dtype(vertex, byte_order)
    needed = vertex.count * dtype.itemsize
    available = len(data) - offset
    if available < needed:
        raise PointCloudDecodeError(
            f"{name}: truncated binary PLY, {vertex.count} vertices need {needed} bytes, "
            f"{max(available, 0)} bytes present"
        )
    records = np.frombuffer(data, dtype=dtype, count=vertex.count, offset=offset)
    return np.stack([records[axis].astype(np.float64) for axis in "xyz"], axis=1)


def _element_dtype(element: PlyElement, byte_order: str) -> np.dtype:
    """Packed structured dtype of one element row (no list properties)."""
    # Only x, y, z are ever read; every other property gets a positional name
    # so repeated or odd names in sloppy files cannot make numpy refuse the dtype.
    fields = []
    for index, prop in enumerate(element.properties):
        taken = any(name == prop.name for name, _ in fields)
        field = prop.name if prop.name in ("x", "y", "z") and not taken else f"_{index}"
        fields.append((field, byte_order + prop.dtype))
    return np.dtype(fields)


def encode_ply(points: np.ndarray, encoding: str = "binary_little_endian") -> bytes:
    """Encodes (N, 3) points as a PLY with one vertex element of x, y, z.

    Binary encodings store float32: half the size and what scanners deliver,
    about 7 significant digits (store .npy when float64 matters). ASCII stores
    double at 17 significant digits, lossless, since text gains nothing from
    rounding.
    """
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown PLY encoding '{encoding}', expected one of {ENCODINGS}")
    text = encoding == "ascii"
    points = np.asarray(points, dtype=np.float64 if text else np.float32).reshape(-1, 3)
    kind = "double" if text else "float"
    header = (
        "ply\n"
        f"format {encoding} 1.0\n"
        f"element vertex {len(points)}\n"
        f"property {kind} x\nproperty {kind} y\nproperty {kind} z\n"
        "end_header\n"
    ).encode("ascii")
    if text:
        return header + format_rows(points, "%.17g")
    byte_order = "<" if encoding == "binary_little_endian" else ">"
    return header + points.astype(byte_order + "f4").tobytes()

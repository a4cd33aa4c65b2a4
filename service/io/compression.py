"""Decompression of the codecs the readers meet.

LZF (PCD's binary_compressed) goes through python-lzf, liblzf's own C code (the library PCL
writes with), measured 35x faster than the pure-Python decoder of amr.io.pcd. python-lzf
ships no wheels (pip compiles it, which needs a C compiler), so it is in the optional `formats`
extra rather than a core dependency; without it the pure-Python decoder reads the same files.
"""

from __future__ import annotations

from .errors import PointCloudDecodeError


def lzf_decompress_exact(compressed: bytes, raw_size: int, name: str = "<upload>") -> bytes:
    """The raw_size bytes an LZF stream decompresses to; anything else is corrupt data.

    python-lzf allocates raw_size bytes up front, so callers check raw_size against what the
    header can justify before calling (a small stream may declare gigabytes).
    """
    try:
        import lzf
    except ImportError:
        from .pcd import lzf_decompress

        return lzf_decompress(compressed, raw_size, name)
    if raw_size == 0:  # python-lzf refuses a zero output size
        if compressed:
            raise PointCloudDecodeError(f"{name}: LZF data for 0 raw bytes is not empty")
        return b""
    try:
        raw = lzf.decompress(bytes(compressed), raw_size)
    except ValueError as exc:  # python-lzf's word for a corrupt or truncated stream
        raise PointCloudDecodeError(f"{name}: corrupt or truncated LZF data ({exc})") from None
    if raw is None:
        raise PointCloudDecodeError(f"{name}: LZF data decompresses to more than the {raw_size} bytes declared")
    if len(raw) != raw_size:
        raise PointCloudDecodeError(f"{name}: LZF data decompressed to {len(raw)} bytes, {raw_size} expected")
    return raw

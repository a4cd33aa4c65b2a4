"""glibc malloc settings for the chain's working set (Linux; elsewhere nothing is changed).

Every graph run and every numpy pass of a registration allocates its intermediate arrays afresh
(onnxruntime's memory arena is off: it held a 100k-point pair's peak at 1.2 GB instead of 885 MB).
glibc serves blocks from 128 kB up with mmap and gives them back at free, so every run faults its
working set in again, page by page: 2400-3500 minor page faults per backbone run of a 4.5k-point
cloud, a quarter of its time on the development VM (4 us a fault). Raising the mmap threshold to
its 32 MiB maximum and the trim threshold to 256 MiB keeps freed blocks in the heap for the next
pass to reuse (130 faults per run; a registration 0.95x the time, docs/RESULTS.md "Issue 22:
speed, session 15"). The cost: up to 256 MiB of freed memory stays with the process after a
request instead of going back to the kernel; blocks above 32 MiB (the structure codes of a cloud
with more than about 350 superpoints) are mapped and returned as before.

The settings are process-wide; `Runtime.load` applies them unless told not to
(`Runtime.load(..., tune_allocator=False)`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys

# mallopt parameter numbers of glibc's malloc.h
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's largest on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX)
TRIM_THRESHOLD = 256 * 1024 * 1024


def glibc() -> ctypes.CDLL | None:
    """The process's C library when it is glibc, else None (musl's mallopt is a stub; macOS and
    Windows have none)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "gnu_get_libc_version") else None


@functools.cache
def keep_freed_memory() -> bool:
    """Sets glibc's mmap and trim thresholds (once per process); True when they are in effect."""
    libc = glibc()
    return libc is not None and all(libc.mallopt(ctypes.c_int(parameter), ctypes.c_int(value)) == 1
                                    for parameter, value in ((M_MMAP_THRESHOLD, MMAP_THRESHOLD),
                                                             (M_TRIM_THRESHOLD, TRIM_THRESHOLD)))


__all__ = ["glibc", "keep_freed_memory"]

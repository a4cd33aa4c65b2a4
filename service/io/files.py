"""Writing files so that a reader, or a killed run, never sees half of one."""

from __future__ import annotations

import os
from pathlib import Path


def write_atomically(path: Path, data: bytes) -> None:
    """Writes through a temporary file and a rename, so a killed run never leaves half a file.

    The temporary name carries the process id: two processes writing one path at once (two
    trainers sharing a feature cache) each rename their own file, and the last one wins whole.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_bytes(data)
    os.replace(temporary, path)

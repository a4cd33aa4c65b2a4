"""The batch's results: the JSON-lines file, the progress bar, and what is derived from the
consecutive results (the chained trajectory files and the merged cloud)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from amr.errors import InputError
from amr.geometry import apply, grid_subsample, invert
from amr.io import (
    DepthCamera,
    read_point_cloud,
    write_atomically,
    write_point_cloud,
)

from .plan import PlannedPair
from .posegraph import trajectory_kitti, trajectory_tum


def read_results(out: Path, retry_errors: bool = False) -> dict[str, dict]:
    """The complete lines of an earlier run's results file, by pair id (the last line wins).

    Repairs the file for appending: a partial last line (no newline: the run was killed while
    writing it) is cut off, and with retry_errors the error lines are removed (the file is
    rewritten through a rename). A malformed line elsewhere is not ours to guess at: ValueError.
    """
    if not out.is_file():
        return {}
    data = out.read_bytes()
    complete_end = data.rfind(b"\n") + 1
    if complete_end < len(data):
        with open(out, "r+b") as f:
            f.truncate(complete_end)
    records: dict[str, dict] = {}
    for number, line in enumerate(data[:complete_end].decode("utf-8", errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise InputError(f"{out} line {number} is not JSON ({exc}); remove or fix that line") from exc
        if not isinstance(record, dict) or not isinstance(record.get("id"), str):
            raise InputError(f"{out} line {number} is not a batch result (no pair id)")
        records[record["id"]] = record
    if retry_errors and any("error" in r for r in records.values()):
        records = {pair_id: r for pair_id, r in records.items() if "error" not in r}
        write_atomically(out, "".join(json.dumps(r) + "\n" for r in records.values()).encode())
    return records


class ProgressLine:
    """A tqdm bar of one phase on stderr, shown only on a terminal (a log file or a pipe gets no
    carriage-return noise) and never when quiet; counts the failures in its postfix."""

    def __init__(self, total: int, phase: str, unit: str, quiet: bool) -> None:
        from tqdm import tqdm

        self.done = self.failed = 0
        self.bar = tqdm(total=total, desc=phase, unit=f" {unit}", file=sys.stderr, leave=True,
                        disable=quiet or not sys.stderr.isatty())

    def advance(self, failed: bool = False) -> None:
        self.done += 1
        self.failed += failed
        if failed:
            self.bar.set_postfix(failed=self.failed, refresh=False)
        self.bar.update()

    def finish(self) -> None:
        self.bar.close()


def chain_to_first_frame(scan_names: list[str], records: dict[str, dict]) -> tuple[list[np.ndarray], list[str]]:
    """Transforms (4, 4) bringing scans 0..k into scan 0's frame through the consecutive pairs'
    results, for the longest unbroken prefix k; and the names of the scans after the first
    missing or failed pair (their chain to scan 0 is broken)."""
    to_first = [np.eye(4)]
    for index, (source, target) in enumerate(zip(scan_names, scan_names[1:], strict=False)):
        record = records.get(PlannedPair(source, target).id)
        if record is None or "error" in record:
            return to_first, scan_names[index + 1:]
        # the pair maps scan i into scan i+1's frame, so scan i+1 reaches scan i by its inverse
        to_first.append(to_first[-1] @ invert(np.asarray(record["transform"], dtype=np.float64)))
    return to_first, []


def write_merged_cloud(path: Path, scans: list[Path], records: dict[str, dict], voxel: float,
                       camera: DepthCamera | None = None) -> dict[str, Any]:
    """Writes the scans reachable from the first through consecutive results, in its frame,
    downsampled to voxel (data units), and says which scans were left out."""
    to_first, broken = chain_to_first_frame([scan.name for scan in scans], records)
    # downsampling each scan first bounds the memory of the union for large scans
    moved = [grid_subsample(apply(transform, read_point_cloud(scan, camera=camera)), voxel)
             for scan, transform in zip(scans, to_first, strict=False)]
    points = grid_subsample(np.concatenate(moved), voxel)
    write_point_cloud(path, points)
    return {"path": str(path), "scans": len(moved), "points": len(points), "skipped_scans": broken}


def trajectory_paths(out: Path) -> tuple[Path, Path]:
    """The KITTI and TUM trajectory files of a results file: results.jsonl -> results.kitti.txt,
    results.tum.txt."""
    return out.parent / (out.stem + ".kitti.txt"), out.parent / (out.stem + ".tum.txt")


def tum_timestamp(scan: Path, index: int) -> str:
    """A scan's TUM timestamp: its file stem when that is a number (TUM names frames by their
    time, 1305031102.175304.png), else its index in the folder."""
    try:
        float(scan.stem)
    except ValueError:
        return str(index)
    return scan.stem


def write_trajectories(out: Path, scans: list[Path], records: dict[str, dict]) -> dict[str, Any]:
    """Writes the poses of the scans that the consecutive results chain to scan 0 (the world
    frame: its pose is the identity), one line per scan in folder order, in two formats:

      KITTI odometry  12 numbers: the pose's top 3 rows (R | t), row-major
      TUM RGB-D       timestamp tx ty tz qx qy qz qw (unit quaternion, scalar last)

    A pose maps the scan's points into scan 0's frame (p_0 = R p_i + t), in the data's units.
    The chain stops at the first missing or failed consecutive pair; the scans after it are
    named in "skipped_scans" and have no line.
    """
    to_first, broken = chain_to_first_frame([scan.name for scan in scans], records)
    kitti_path, tum_path = trajectory_paths(out)
    stamps = [float(tum_timestamp(scan, index)) for index, scan in enumerate(scans[:len(to_first)])]
    write_atomically(kitti_path, trajectory_kitti(to_first).encode())
    write_atomically(tum_path, ("# timestamp tx ty tz qx qy qz qw\n" + trajectory_tum(to_first, stamps)).encode())
    return {"kitti": str(kitti_path), "tum": str(tum_path), "scans": len(to_first), "skipped_scans": broken}

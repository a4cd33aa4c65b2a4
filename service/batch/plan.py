"""The batch's first stage: the scans of a folder and the pairs to register."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from amr.errors import InputError
from amr.io import (
    SUPPORTED_FORMATS,
)

PAIR_MODES = ("consecutive", "all")


@dataclass(frozen=True)
class PlannedPair:
    """One registration to run: source and target are scan file names in the batch folder."""

    source: str
    target: str

    @property
    def id(self) -> str:
        return f"{self.source}->{self.target}"


DEPTH_IMAGE_FORMATS = ("png",)


def discover_scans(folder: Path) -> list[Path]:
    """The point cloud files of a folder (readable extensions, not recursive), sorted by name.

    A folder that holds depth images: its depth images alone, since depth datasets keep text
    files beside them (7-Scenes' frame-*.pose.txt, TUM's associations) that would read as XYZ.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} is not a folder")
    scans = sorted((p for p in folder.iterdir()
                    if p.is_file() and p.suffix.lower().lstrip(".") in SUPPORTED_FORMATS),
                   key=lambda p: p.name)
    depth_images = [p for p in scans if p.suffix.lower().lstrip(".") in DEPTH_IMAGE_FORMATS]
    if depth_images:
        scans = depth_images
    if len(scans) < 2:
        raise InputError(f"{folder} holds {len(scans)} point cloud file(s) "
                         f"({', '.join('.' + f for f in SUPPORTED_FORMATS)}); a batch needs at least 2")
    return scans


def plan_pairs(scan_names: list[str], how: str | Path) -> list[PlannedPair]:
    """The pairs to register: "consecutive" (i, i+1), "all" (i < j), or a text file of
    `source target` scan names, one pair per line (blank lines and `#` comments ignored)."""
    if isinstance(how, str) and how in PAIR_MODES:
        if how == "consecutive":
            return [PlannedPair(a, b) for a, b in zip(scan_names, scan_names[1:], strict=False)]
        return [PlannedPair(a, b) for i, a in enumerate(scan_names) for b in scan_names[i + 1:]]
    path = Path(how)
    if not path.is_file():
        raise FileNotFoundError(f"--pairs {how}: not {' or '.join(PAIR_MODES)}, and no such pair list file")
    known, pairs, seen = set(scan_names), [], set()
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        where = f"{path.name} line {number}"
        if len(words) != 2:
            raise InputError(f"{where}: expected `source target`, got {line.strip()!r}")
        unknown = [name for name in words if name not in known]
        if unknown:
            raise InputError(f"{where}: no scan named {', '.join(unknown)} in the folder "
                             f"(scans: {', '.join(scan_names[:5])}{', ...' if len(scan_names) > 5 else ''})")
        if words[0] == words[1]:
            raise InputError(f"{where}: a scan cannot be registered onto itself ({words[0]})")
        pair = PlannedPair(words[0], words[1])
        if pair.id in seen:
            raise InputError(f"{where}: the pair {words[0]} {words[1]} is listed twice")
        seen.add(pair.id)
        pairs.append(pair)
    if not pairs:
        raise InputError(f"{path}: lists no pairs")
    return pairs



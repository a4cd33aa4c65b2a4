"""Evaluation pair sets: which clouds to register and the ground-truth transform.

Three layouts load into the same `PairSet`:

- pairs_json: a folder with the project's `pairs.json` (see data/README.md);
- 3dmatch: 3DMatch / 3DLoMatch benchmark scene folders (`cloud_bin_*.ply`, `gt.log`);
- kitti: KITTI odometry (`sequences/<seq>/velodyne/*.bin`, `poses/<seq>.txt`).

Convention everywhere: `T_target_source` is a 4x4 float64 rigid transform
mapping source points into the target frame, p_tgt = R @ p_src + t.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from amr.geometry.transforms import NotRigidError, check_rigid

from .clouds import read_point_cloud, read_velodyne_bin
from .errors import PairSetError
from .files import write_atomically

CONVENTION = "T_target_source maps source into target: p_tgt = R @ p_src + t"
PAIR_KEYS = ("id", "source", "target", "T_target_source", "overlap")
# FCGF / GeoTransformer KITTI protocol: a pair's frames are at least this far apart.
KITTI_MIN_DISTANCE_M = 10.0


@dataclass(frozen=True, eq=False)
class Pair:
    """One registration problem with its ground truth.

    eq=False: comparing ndarray fields with == is ambiguous, so pairs compare
    (and hash) by identity; compare `id`s instead.
    """

    id: str
    source: Path
    target: Path
    T_target_source: np.ndarray  # (4, 4) float64, p_tgt = R @ p_src + t
    overlap: float | None = None  # fraction of overlap in [0, 1], when the set gives it
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        transform = np.array(self.T_target_source, dtype=np.float64)
        transform.setflags(write=False)  # frozen means the matrix too
        object.__setattr__(self, "T_target_source", transform)

    def load_source(self) -> np.ndarray:
        """Source points, (N, 3) float64 in the source file's unit."""
        return load_cloud(self.source)

    def load_target(self) -> np.ndarray:
        """Target points, (M, 3) float64 in the target file's unit."""
        return load_cloud(self.target)


@dataclass
class PairSet:
    name: str
    root: Path
    kind: str  # "pairs_json" | "3dmatch" | "kitti" | "mixed" (load_pair_sets)
    pairs: list[Pair]

    def __len__(self) -> int:
        return len(self.pairs)

    def __iter__(self) -> Iterator[Pair]:
        return iter(self.pairs)


def load_cloud(path: str | os.PathLike[str]) -> np.ndarray:
    """Reads any supported cloud file, KITTI velodyne .bin included: (N, 3) float64."""
    path = Path(path)
    if path.suffix.lower() == ".bin":
        return read_velodyne_bin(path)
    return read_point_cloud(path)


# ----------------------------------------------------------------- detection


def load_pair_set(path: str | os.PathLike[str]) -> PairSet:
    """Loads a pair set, detecting its layout.

    `path` may be a pairs.json file, a folder holding pairs.json, a 3DMatch
    scene folder (cloud_bin_*.ply + gt.log) or a KITTI odometry root
    (sequences/ + poses/). pairs.json wins when a folder has several.

    Raises:
        FileNotFoundError: the path, or a file the set refers to, is missing,
            or the folder matches no known layout (the message lists what was looked for).
        ValueError: a malformed index file (bad matrix, bad line).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"pair set not found: {path}")
    if path.is_file():
        if path.suffix.lower() == ".json":
            return load_pairs_json(path)
        if path.name == "gt.log":
            return load_3dmatch(path.parent)
        raise PairSetError(f"{path}: not a pair set file (expected pairs.json or gt.log)")
    if (path / "pairs.json").is_file():
        return load_pairs_json(path / "pairs.json")
    if (path / "gt.log").is_file():
        return load_3dmatch(path)
    if (path / "sequences").is_dir() and (path / "poses").is_dir():
        return load_kitti(path)
    raise FileNotFoundError(
        f"{path}: no known pair set layout; looked for pairs.json, gt.log "
        "(3DMatch: cloud_bin_*.ply + gt.log) and sequences/ + poses/ (KITTI odometry)"
    )


def load_pair_sets(paths: list[str | os.PathLike[str]]) -> PairSet:
    """Loads several pair sets (any layouts `load_pair_set` reads) as one, in the order given.

    One path gives that set unchanged. Several give a set named "a+b" whose
    pairs are the sets' pairs concatenated; `root` is the first set's (each
    pair keeps its own absolute paths). Training reads a mixture this way,
    for example the main synthetic split plus a low-overlap one.

    Raises:
        ValueError: no path, or two sets share a pair id (a pair's id keys
            caches, so ids must stay unique; the message names the id).
        FileNotFoundError, ValueError: as `load_pair_set`, for any one set.
    """
    if not paths:
        raise PairSetError("load_pair_sets: no pair set given")
    sets = [load_pair_set(path) for path in paths]
    if len(sets) == 1:
        return sets[0]
    pairs = [pair for pair_set in sets for pair in pair_set.pairs]
    _check_unique_ids(pairs, Path("+".join(str(path) for path in paths)))
    kinds = {pair_set.kind for pair_set in sets}
    return PairSet(name="+".join(pair_set.name for pair_set in sets), root=sets[0].root,
                   kind=kinds.pop() if len(kinds) == 1 else "mixed", pairs=pairs)


# ---------------------------------------------------------------- pairs.json


def load_pairs_json(path: str | os.PathLike[str]) -> PairSet:
    """Loads the project's pairs.json; paths inside are relative to its folder.

    Each pair needs id, source, target and T_target_source (4x4 row-major);
    an optional "overlap" (fraction) fills Pair.overlap, all other keys go
    to Pair.meta unchanged.
    """
    path = Path(path)
    root = path.parent
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise PairSetError(f"{path}: not valid JSON ({exc})") from exc
    entries = document.get("pairs") if isinstance(document, dict) else None
    if not isinstance(entries, list):
        raise PairSetError(f"{path}: expected an object with a 'pairs' list")
    pairs = [_pair_from_entry(entry, index, root, path) for index, entry in enumerate(entries)]
    _check_unique_ids(pairs, path)
    _check_files_exist(pairs, path)
    name = str(document.get("set") or root.name)
    return PairSet(name=name, root=root, kind="pairs_json", pairs=pairs)


def _pair_from_entry(entry: Any, index: int, root: Path, where: Path) -> Pair:
    if not isinstance(entry, dict):
        raise PairSetError(f"{where}: pair {index} is not an object")
    missing = [key for key in ("source", "target", "T_target_source") if key not in entry]
    if missing:
        raise PairSetError(f"{where}: pair {index} lacks {', '.join(missing)}")
    pair_id = str(entry.get("id", f"pair_{index:04d}"))
    transform = check_transform(entry["T_target_source"], f"{where}: pair '{pair_id}'")
    overlap = entry.get("overlap")
    if overlap is not None:
        overlap = check_overlap(overlap, f"{where}: pair '{pair_id}'")
    meta = {key: value for key, value in entry.items() if key not in PAIR_KEYS}
    return Pair(
        id=pair_id,
        source=root / entry["source"],
        target=root / entry["target"],
        T_target_source=transform,
        overlap=overlap,
        meta=meta,
    )


def check_transform(matrix: Any, where: str) -> np.ndarray:
    """Returns a pair's `T_target_source` as a (4, 4) float64 rigid transform (see
    `amr.geometry.check_rigid`), or PairSetError saying where it is wrong."""
    try:
        return check_rigid(matrix, f"{where}: T_target_source")
    except NotRigidError as exc:
        raise PairSetError(str(exc)) from None


def check_overlap(value: Any, where: str) -> float:
    """An overlap fraction in [0, 1], or ValueError (a percentage is refused, not guessed)."""
    try:
        overlap = float(value)
    except (TypeError, ValueError) as exc:
        raise PairSetError(f"{where}: overlap {value!r} is not a number") from exc
    if not 0.0 <= overlap <= 1.0:
        raise PairSetError(f"{where}: overlap {overlap} is not a fraction in [0, 1]")
    return overlap


def _check_unique_ids(pairs: list[Pair], where: Path) -> None:
    seen: set[str] = set()
    for pair in pairs:
        if pair.id in seen:
            raise PairSetError(f"{where}: pair id '{pair.id}' appears twice")
        seen.add(pair.id)


def _check_files_exist(pairs: list[Pair], where: Path) -> None:
    # Failing at load time names the bad entry; failing mid-evaluation would not.
    for pair in pairs:
        for role, cloud in (("source", pair.source), ("target", pair.target)):
            if not cloud.is_file():
                raise FileNotFoundError(f"{where}: pair '{pair.id}' {role} file not found: {cloud}")


def write_pair_set(root: str | os.PathLike[str], pairs: list[dict], name: str) -> Path:
    """Writes root/pairs.json in the project format and returns its path.

    Each dict needs id, source, target (paths, relative to root or absolute
    under root) and T_target_source (4x4 array-like); "overlap" (fraction) is
    optional; any other keys are written as given (numpy values converted).
    The file is written to a temporary name and renamed, so a reader never
    sees half of it.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    entries = [_entry_from_dict(pair, index, root) for index, pair in enumerate(pairs)]
    ids = [entry["id"] for entry in entries]
    duplicates = sorted({i for i in ids if ids.count(i) > 1})
    if duplicates:
        raise PairSetError(f"write_pair_set: duplicate pair ids {duplicates}")
    document = {"set": name, "convention": CONVENTION, "pairs": entries}
    target = root / "pairs.json"
    write_atomically(target, (json.dumps(document, indent=1, default=_json_default) + "\n").encode("utf-8"))
    return target


def _entry_from_dict(pair: dict, index: int, root: Path) -> dict[str, Any]:
    missing = [key for key in ("id", "source", "target", "T_target_source") if key not in pair]
    if missing:
        raise PairSetError(f"write_pair_set: pair {index} lacks {', '.join(missing)}")
    pair_id = str(pair["id"])
    where = f"write_pair_set: pair '{pair_id}'"
    entry: dict[str, Any] = {
        "id": pair_id,
        "source": _relative_to_root(pair["source"], root, where),
        "target": _relative_to_root(pair["target"], root, where),
        "T_target_source": check_transform(pair["T_target_source"], where).tolist(),
    }
    if pair.get("overlap") is not None:
        entry["overlap"] = check_overlap(pair["overlap"], where)
    entry.update({key: value for key, value in pair.items() if key not in PAIR_KEYS})
    return entry


def _relative_to_root(path: str | os.PathLike[str], root: Path, where: str) -> str:
    path = Path(path)
    if not path.is_absolute():
        return path.as_posix()
    for base in (root, root.resolve()):
        if path.is_relative_to(base):
            return path.relative_to(base).as_posix()
    raise PairSetError(f"{where}: {path} is not under {root}")


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return value.as_posix()
    raise TypeError(f"write_pair_set: {type(value).__name__} is not JSON serialisable")


def save_cloud_npy(
    root: str | os.PathLike[str], rel_path: str | os.PathLike[str], points: np.ndarray
) -> str:
    """Saves (N, 3) points as float32 root/rel_path (.npy) and returns rel_path as a posix string.

    float32 halves dataset size; its ~1e-7 relative precision is far below sensor noise.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise PairSetError(f"save_cloud_npy: expected (N, 3) points, got shape {points.shape}")
    relative = Path(rel_path)
    if relative.is_absolute():
        raise PairSetError(f"save_cloud_npy: rel_path must be relative, got {relative}")
    destination = Path(root) / relative
    destination.parent.mkdir(parents=True, exist_ok=True)
    np.save(destination, np.ascontiguousarray(points, dtype=np.float32), allow_pickle=False)
    return relative.as_posix()


# ------------------------------------------------------------------- 3DMatch

_FRAGMENT = re.compile(r"cloud_bin_(\d+)\.ply$")


def load_3dmatch(scene: str | os.PathLike[str]) -> PairSet:
    """Loads one 3DMatch / 3DLoMatch scene folder: cloud_bin_<k>.ply fragments and gt.log.

    gt.log (Redwood trajectory format) holds one record per pair: a line
    "i j n" (fragment indices, number of fragments) and the 4 rows of a 4x4
    matrix. The matrix maps fragment j's points into fragment i's frame, so
    source = cloud_bin_j, target = cloud_bin_i, T_target_source = the matrix.

    An optional gt_overlap.log with lines "i j overlap" (a fraction) fills
    Pair.overlap; pairs it does not mention keep None.
    """
    scene = Path(scene)
    records = read_gt_log(scene / "gt.log")
    overlaps = read_gt_overlap(scene / "gt_overlap.log")
    pairs = []
    for (i, j, n_fragments), transform in records:
        pairs.append(
            Pair(
                id=f"{scene.name}/{j}_to_{i}",
                source=scene / f"cloud_bin_{j}.ply",
                target=scene / f"cloud_bin_{i}.ply",
                T_target_source=check_transform(transform, f"{scene / 'gt.log'}: pair {i} {j}"),
                overlap=overlaps.get((i, j)),
                meta={"fragment_source": j, "fragment_target": i, "n_fragments": n_fragments},
            )
        )
    _check_files_exist(pairs, scene / "gt.log")
    return PairSet(name=scene.name, root=scene, kind="3dmatch", pairs=pairs)


def read_gt_log(path: Path) -> list[tuple[tuple[int, int, int], np.ndarray]]:
    """Parses a Redwood/3DMatch trajectory log into ((i, j, n), (4, 4) matrix) records."""
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    if len(lines) % 5:
        raise PairSetError(
            f"{path}: {len(lines)} non-blank lines, expected 5 per pair (header + 4 matrix rows)"
        )
    records = []
    for start in range(0, len(lines), 5):
        header, rows = lines[start], lines[start + 1 : start + 5]
        try:
            i, j, n = (int(word) for word in header[:3])
            matrix = np.array([[float(word) for word in row] for row in rows])
        except ValueError as exc:
            raise PairSetError(f"{path}: line {start + 1}: bad record ({exc})") from exc
        if len(header) < 3 or matrix.shape != (4, 4):
            raise PairSetError(f"{path}: line {start + 1}: expected 'i j n' and 4 rows of 4 numbers")
        records.append(((i, j, n), matrix))
    return records


def read_gt_overlap(path: Path) -> dict[tuple[int, int], float]:
    """Parses "i j overlap" lines into {(i, j): overlap}; {} when the file is absent."""
    if not path.is_file():
        return {}
    overlaps = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        words = line.split()
        if not words:
            continue
        if len(words) < 3:
            raise PairSetError(f"{path}: line {number}: expected 'i j overlap'")
        try:
            key = (int(words[0]), int(words[1]))
        except ValueError as exc:
            raise PairSetError(f"{path}: line {number}: bad fragment indices") from exc
        overlaps[key] = check_overlap(words[2], f"{path}: line {number}")
    return overlaps


# --------------------------------------------------------------------- KITTI


def load_kitti(root: str | os.PathLike[str], min_distance: float = KITTI_MIN_DISTANCE_M) -> PairSet:
    """Loads a KITTI odometry folder as pairs of velodyne scans.

    Layout: sequences/<seq>/velodyne/<frame:06d>.bin, poses/<seq>.txt (one
    line per frame: 12 numbers, the row-major 3x4 camera-0-to-world pose P)
    and sequences/<seq>/calib.txt (line "Tr:" with the 3x4 velodyne-to-camera-0
    transform; identity when the file or the line is missing). Sequences
    without a poses file (the KITTI test split) are skipped.

    Pairs follow the FCGF / GeoTransformer protocol: starting at frame 0, a
    frame i is paired with the first later frame j whose camera centre is at
    least `min_distance` metres from i's; the next search starts at j + 1
    (pairs do not chain); when no such j exists the search moves on to i + 1.
    Published pair lists may differ from this rule by a frame, so a root
    `pairs.txt` with lines "seq i j" replaces the rule and is used as given.

    Ground truth (source i, target j), both in velodyne frames:
    T_target_source = inv(Tr) @ inv(P_j) @ P_i @ Tr, from the raw poses (the
    ICP refinement some papers apply is not done here).
    """
    root = Path(root)
    sequences = _kitti_sequences(root)
    if not sequences:
        raise FileNotFoundError(
            f"{root}: no KITTI sequence with both sequences/<seq>/velodyne/ and poses/<seq>.txt"
        )
    poses = {seq: read_kitti_poses(root / "poses" / f"{seq}.txt") for seq in sequences}
    calibrations = {
        seq: read_kitti_calibration(root / "sequences" / seq / "calib.txt") for seq in sequences
    }
    listed = _read_kitti_pair_list(root / "pairs.txt")
    if listed is None:
        frame_pairs = [
            (seq, i, j)
            for seq in sequences
            for i, j in kitti_distance_pairs(poses[seq], min_distance)
        ]
    else:
        frame_pairs = listed
    pairs = []
    for seq, i, j in frame_pairs:
        if seq not in poses:
            raise PairSetError(
                f"{root / 'pairs.txt'}: sequence {seq} has no velodyne folder or poses"
            )
        pairs.append(_kitti_pair(root, seq, i, j, poses[seq], calibrations[seq]))
    _check_files_exist(pairs, root)
    return PairSet(name=root.name, root=root, kind="kitti", pairs=pairs)


def _kitti_sequences(root: Path) -> list[str]:
    return sorted(
        folder.name
        for folder in (root / "sequences").iterdir()
        if (folder / "velodyne").is_dir() and (root / "poses" / f"{folder.name}.txt").is_file()
    )


def read_kitti_poses(path: Path) -> np.ndarray:
    """Reads a KITTI poses file into (F, 4, 4) float64 camera-0-to-world matrices."""
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise PairSetError(f"{path}: not a KITTI poses file ({exc})") from exc
    if values.shape[1] != 12:
        raise PairSetError(f"{path}: expected 12 numbers per line, got {values.shape[1]}")
    return _homogeneous(values.reshape(-1, 3, 4))


def read_kitti_calibration(path: Path) -> np.ndarray:
    """The (4, 4) velodyne-to-camera-0 transform "Tr" of a calib.txt; identity if absent."""
    if not path.is_file():
        return np.eye(4)
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            try:
                values = np.array([float(word) for word in rest.split()])
            except ValueError as exc:
                raise PairSetError(f"{path}: bad Tr line ({exc})") from exc
            if values.size != 12:
                raise PairSetError(f"{path}: Tr should have 12 numbers, got {values.size}")
            return _homogeneous(values.reshape(1, 3, 4))[0]
    return np.eye(4)


def _homogeneous(poses_3x4: np.ndarray) -> np.ndarray:
    """(F, 3, 4) -> (F, 4, 4) by appending the row (0, 0, 0, 1)."""
    result = np.zeros((len(poses_3x4), 4, 4))
    result[:, :3, :] = poses_3x4
    result[:, 3, 3] = 1.0
    return result


def kitti_distance_pairs(
    poses: np.ndarray, min_distance: float | Sequence[float] = KITTI_MIN_DISTANCE_M
) -> list[tuple[int, int]]:
    """Frame pairs (i, j) by the distance rule of `load_kitti`: from frame i, the first j at least
    min_distance away, then on from j + 1. Several distances are taken in turn, one a pair
    (farther pairs for validation, bench/kitti_far_pairs.py).

    poses: (F, 4, 4) camera-to-world; distances are between camera centres (metres).
    """
    steps = [float(min_distance)] if np.isscalar(min_distance) else [float(d) for d in min_distance]
    centres = poses[:, :3, 3]
    pairs = []
    i = 0
    while i < len(centres) - 1:
        distances = np.linalg.norm(centres[i + 1 :] - centres[i], axis=1)
        far = np.flatnonzero(distances >= steps[len(pairs) % len(steps)])
        if far.size == 0:
            i += 1
            continue
        j = i + 1 + int(far[0])
        pairs.append((i, j))
        i = j + 1
    return pairs


def _read_kitti_pair_list(path: Path) -> list[tuple[str, int, int]] | None:
    """Lines "seq i j" ('#' comments) -> [(seq as 2 digits, i, j)]; None when absent."""
    if not path.is_file():
        return None
    pairs = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        try:
            seq, i, j = words
            pairs.append((f"{int(seq):02d}", int(i), int(j)))
        except ValueError as exc:
            raise PairSetError(f"{path}: line {number}: expected 'seq i j', got '{line}'") from exc
    return pairs


def _kitti_pair(
    root: Path, seq: str, i: int, j: int, poses: np.ndarray, calibration: np.ndarray
) -> Pair:
    if not (0 <= i < len(poses) and 0 <= j < len(poses)):
        raise PairSetError(
            f"{root}: sequence {seq} pair ({i}, {j}) is outside its {len(poses)} poses"
        )
    velodyne_to_camera = calibration
    camera_to_velodyne = np.linalg.inv(velodyne_to_camera)
    transform = camera_to_velodyne @ np.linalg.inv(poses[j]) @ poses[i] @ velodyne_to_camera
    folder = root / "sequences" / seq / "velodyne"
    return Pair(
        id=f"{seq}/{i:06d}_to_{j:06d}",
        source=folder / f"{i:06d}.bin",
        target=folder / f"{j:06d}.bin",
        T_target_source=transform,
        overlap=None,
        meta={
            "sequence": seq,
            "frame_source": i,
            "frame_target": j,
            "distance_m": float(np.linalg.norm(poses[j][:3, 3] - poses[i][:3, 3])),
        },
    )

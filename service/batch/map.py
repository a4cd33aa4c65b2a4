"""`amr batch DIR --map OUTDIR`: every scan of a folder placed in one frame.

Stages (each resumable, since every registration is a line of OUTDIR/pairs.jsonl and every
encoding a file of its cache, as in any batch):

1. the window edges (each scan with the next `window` ones, or every pair of a small folder)
   are planned and registered; this encodes every scan once;
2. loop-closure candidates: the `loop_candidates` scans most similar to each scan outside its
   window, by a descriptor pooled from its cached encoding, are registered too;
3. the pose graph over the trusted edges is optimised with a line process, which prunes the
   edges that disagree with the rest (amr.batch.posegraph);
4. OUTDIR gets poses.json, trajectory.kitti.txt, trajectory.tum.txt, edges.jsonl and map.ply.

Scans no kept edge connects to scan 0 are listed as unconnected, never placed by a guess.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, OptionsError
from ..geometry import apply, grid_subsample
from ..io import DepthCamera, read_point_cloud, write_atomically, write_point_cloud
from ..options import RegistrationOptions, missing_library
from ..runtime.encodings import load_encoding
from .cache import encoding_cache_folder, encoding_cache_path
from .executors import Executor
from .plan import PlannedPair, discover_scans
from .posegraph import (
    ALL_PAIRS_UP_TO,
    LOOP_CANDIDATES,
    WINDOW,
    Edge,
    candidate_edges,
    chained_poses,
    edge_information,
    optimise_pose_graph,
    scan_descriptor,
    trajectory_kitti,
    trajectory_tum,
)
from .results import read_results, tum_timestamp
from .run import load_bundle_runtime, run_batch

# Correspondences for the information matrices: within this many voxels (open3d's multiway
# registration uses 1.5 voxels too).
INFORMATION_DISTANCE_VOXELS = 1.5
CONVENTION = ("world_from_scan: row-major 4x4 mapping the scan's points into the world frame, which is the "
              "first scan's frame (p_world = R @ p_scan + t, in the scans' units)")


@dataclass
class MapSummary:
    scans: int
    edges: int = 0
    kept: int = 0
    pruned: int = 0
    untrusted: int = 0
    failed: int = 0
    unconnected: list[str] = field(default_factory=list)
    outputs: dict[str, str] = field(default_factory=dict)
    batch: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _write_plan(path: Path, names: list[str], planned: list[tuple[int, int, str]]) -> None:
    text = "".join(f"{names[i]} {names[j]}  # {kind}\n" for i, j, kind in planned)
    write_atomically(path, text.encode())


def run_map(scan_dir: Path, map_dir: Path, bundle: Path | str | None = None,
            options: RegistrationOptions | None = None, workers: int = 1, threads: int = 1,
            window: int = WINDOW, loop_candidates: int = LOOP_CANDIDATES, all_pairs_up_to: int = ALL_PAIRS_UP_TO,
            quiet: bool = True, camera: DepthCamera | None = None, retry_errors: bool = False,
            executor: Executor | None = None) -> MapSummary:
    """Registers the candidate edges of the scans in scan_dir and writes their optimised map to
    map_dir (see the module docstring); a rerun resumes from what map_dir holds."""
    start = time.perf_counter()
    missing = missing_library("open3d", "classical", "amr batch --map (its pose graph)")
    if missing is not None:
        raise OptionsError(missing)
    map_dir = Path(map_dir)
    if map_dir.resolve() == Path(scan_dir).resolve():
        raise OptionsError("write the map outside the scan folder: a rerun would take map.ply for a scan")
    map_dir.mkdir(parents=True, exist_ok=True)
    scans = discover_scans(scan_dir)
    names = [scan.name for scan in scans]
    summary = MapSummary(scans=len(scans))
    results = map_dir / "pairs.jsonl"

    def register(planned: list[tuple[int, int, str]], stage: str) -> None:
        plan_file = map_dir / f"plan_{stage}.txt"
        _write_plan(plan_file, names, planned)
        batch = run_batch(scan_dir, results, plan_file, bundle, options, workers=workers, threads=threads,
                          quiet=quiet, camera=camera, retry_errors=retry_errors, executor=executor)
        summary.batch.append({"stage": stage, **batch.to_dict()})

    window_edges = candidate_edges(len(scans), window, None, 0, all_pairs_up_to)
    register(window_edges, "window")
    planned = window_edges
    voxel = float(summary.batch[-1]["scale"]["voxel_size"])
    if len(scans) > all_pairs_up_to and loop_candidates > 0:
        runtime = load_bundle_runtime(bundle, threads)
        cache = encoding_cache_folder(results)
        descriptors = []
        for scan in scans:
            path = encoding_cache_path(cache, scan, runtime, voxel, camera)
            try:
                # the window stage's cache; a resumed run whose pairs were all done encoded none
                feats_c = (load_encoding(path) if path.is_file()
                           else runtime.encode(read_point_cloud(scan, camera=camera), voxel, scan.name)).feats_c
                descriptors.append(scan_descriptor(feats_c))
            except InputError:
                descriptors.append(None)  # a scan that cannot be encoded matches nothing
        width = next((len(d) for d in descriptors if d is not None), 1)
        table = np.stack([d if d is not None else np.zeros(width) for d in descriptors])
        planned = candidate_edges(len(scans), window, table, loop_candidates, all_pairs_up_to)
        if len(planned) > len(window_edges):
            register(planned, "loops")

    records = read_results(results)
    edges, failed = [], 0
    for i, j, kind in planned:
        record = records.get(PlannedPair(names[i], names[j]).id)
        if record is None or "error" in record:
            failed += 1
            continue
        edges.append(Edge(i, j, np.asarray(record["transform"], dtype=np.float64), record.get("confidence"),
                          record.get("registered"), kind))
    summary.failed = failed

    # the information matrices: each scan read once, downsampled at the batch's voxel
    sampled = [grid_subsample(read_point_cloud(scan, camera=camera), voxel) for scan in scans]
    distance = INFORMATION_DISTANCE_VOXELS * voxel
    information = [edge_information(sampled[e.source], sampled[e.target], e.transform, distance, e.confidence)
                   if e.trusted else np.zeros((6, 6)) for e in edges]
    result = optimise_pose_graph(len(scans), edges, information, max_correspondence_distance=distance)
    summary.edges, summary.kept, summary.pruned = len(edges), sum(result.kept), len(result.pruned)
    summary.untrusted = sum(not e.trusted for e in edges)
    summary.unconnected = [names[i] for i in result.unconnected]
    summary.outputs = write_map(map_dir, scans, edges, result, sampled, voxel, chained_poses(len(scans), edges))
    summary.seconds = time.perf_counter() - start
    write_atomically(map_dir / "summary.json", (json.dumps(summary.to_dict(), indent=1) + "\n").encode())
    return summary


def write_map(map_dir: Path, scans: list[Path], edges: list[Edge], result, sampled: list[np.ndarray], voxel: float,
              chained: list[np.ndarray | None]) -> dict[str, str]:
    """The map's files: poses (optimised, and chained for comparison), trajectories, every
    edge with its fate, and the merged cloud of the placed scans at `voxel`."""
    names = [scan.name for scan in scans]
    poses = {"convention": CONVENTION, "world": names[0],
             "poses": {name: None if pose is None else pose.tolist() for name, pose in zip(names, result.poses,
                                                                                           strict=True)},
             "chained_poses": {name: None if pose is None else pose.tolist() for name, pose in zip(names, chained,
                                                                                                   strict=True)},
             "unconnected": [names[i] for i in result.unconnected]}
    paths = {"poses": map_dir / "poses.json", "kitti": map_dir / "trajectory.kitti.txt",
             "tum": map_dir / "trajectory.tum.txt", "edges": map_dir / "edges.jsonl", "map": map_dir / "map.ply"}
    write_atomically(paths["poses"], (json.dumps(poses, indent=1) + "\n").encode())
    write_atomically(paths["kitti"], trajectory_kitti(result.poses).encode())
    stamps = [float(tum_timestamp(scan, index)) for index, scan in enumerate(scans)]
    write_atomically(paths["tum"], ("# timestamp tx ty tz qx qy qz qw\n" + trajectory_tum(result.poses, stamps)).encode())
    pruned = set(result.pruned)
    lines = []
    for index, edge in enumerate(edges):
        fate = "kept" if result.kept[index] else "pruned" if index in pruned else (
            "untrusted" if not edge.trusted else "unconnected")
        lines.append(json.dumps({"source": names[edge.source], "target": names[edge.target], "kind": edge.kind,
                                 "transform": edge.transform.tolist(), "confidence": edge.confidence,
                                 "registered": edge.registered, "fate": fate}) + "\n")
    write_atomically(paths["edges"], "".join(lines).encode())
    placed = [apply(pose, points) for pose, points in zip(result.poses, sampled, strict=True) if pose is not None]
    write_point_cloud(paths["map"], grid_subsample(np.concatenate(placed), voxel))
    return {key: str(path) for key, path in paths.items()}

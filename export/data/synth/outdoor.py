"""The outdoor generator: towns -> drives -> LiDAR sweeps -> a KITTI odometry folder (`amr synth --domain outdoor`).

`generate_kitti_set` draws scenes 0, 1, 2, ... of a (split, seed), one
sequence each: a town (outdoor_scene.py), a drive through it (drive.py) and
a sweep of the virtual HDL-64E (lidar.py) at every frame, written in the
KITTI layout (kitti.py). Pairs are KITTI's (FCGF / GeoTransformer): from
frame 0, each frame with the first later frame whose camera centre is at
least 10 m away, not chained, computed by `amr.io.pairsets.kitti_distance_pairs`,
the rule `amr eval` applies when it reads the folder. Sequences are drawn
until the requested number of pairs is reached; the last one is cut after
the frame that completes it, so the folder holds exactly that many pairs.

Seeding: sequence `index` draws from
`np.random.SeedSequence([SPLIT_CODES[split], seed, index, OUTDOOR_WORD])`,
spawned into the town, the drive and one stream per sweep; the output does
not depend on the number of worker processes.
"""

from __future__ import annotations

import json
import multiprocessing
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from amr.io.pairsets import KITTI_MIN_DISTANCE_M, kitti_distance_pairs, read_kitti_poses

from .drive import Drive, drive
from .kitti import (
    camera_poses,
    poses_as_written,
    sequence_name,
    sequence_paths,
    sweep_path,
    write_sequence_index,
    write_sweep,
)
from .lidar import render_sweep
from .outdoor_config import OutdoorConfig
from .outdoor_scene import StreetScene, build_street_scene
from .seeds import scene_id, scene_key

FORMAT_VERSION = 1
OUTDOOR_WORD = 0x0D0  # the fourth entropy word: outdoor streams never coincide with indoor ones


def sequence_streams(split: str, seed: int, index: int) -> dict:
    """Independent generators of one sequence: 'layout', 'drive', and 'sweeps' (a SeedSequence; child k: frame k)."""
    root = np.random.SeedSequence(list(scene_key(split, seed, index)) + [OUTDOOR_WORD])
    layout, route, sweeps = root.spawn(3)
    return {"layout": np.random.default_rng(layout), "drive": np.random.default_rng(route), "sweeps": sweeps}


def plan_sequence(split: str, seed: int, index: int, config: OutdoorConfig) -> tuple[StreetScene, Drive, dict]:
    """The town and the drive of sequence `index` (no rendering), and its streams."""
    streams = sequence_streams(split, seed, index)
    scene = build_street_scene(streams["layout"], config.street, scene_id(split, seed, index))
    return scene, drive(scene, streams["drive"], config.drive, config.lidar.height), streams


def frame_pairs(sensor_poses: np.ndarray, min_distance: float = KITTI_MIN_DISTANCE_M) -> list[tuple[int, int]]:
    """KITTI's pairs of a sequence from its velodyne-to-scene poses, as `load_kitti` forms them from poses/NN.txt."""
    return kitti_distance_pairs(poses_as_written(camera_poses(sensor_poses)), min_distance)


def render_sequence(root: Path, seq: str, scene: StreetScene, route: Drive, streams: dict, frames: int,
                    config: OutdoorConfig, threads: int = 1, pair_sweeps_only: bool = False) -> dict:
    """Writes the first `frames` frames of a drive as KITTI sequence `seq`; returns its manifest entry.

    pair_sweeps_only: write the sweeps of the frames in pairs only (poses for
    all frames; each written sweep is the same as in a full run).
    """
    t0 = time.perf_counter()
    poses = route.poses[:frames]
    write_sequence_index(root, seq, poses)
    kitti = read_kitti_poses(sequence_paths(root, seq)["poses"])
    pairs = kitti_distance_pairs(kitti)
    raycaster = scene.mesh.raycasting_scene()
    sweep_seeds = streams["sweeps"].spawn(frames)
    rendered = sorted({k for pair in pairs for k in pair}) if pair_sweeps_only else range(frames)
    counts = []
    for k in rendered:
        sweep = render_sweep(raycaster, scene.mesh, poses[k], np.random.default_rng(sweep_seeds[k]), config.lidar,
                             threads)
        write_sweep(sweep_path(root, seq, k), sweep.records())
        counts.append(len(sweep.points))
    return {
        "sequence": seq,
        "scene": scene.name,
        "layout": scene.layout,
        "frames": frames,
        "sweeps_written": len(counts),
        "length_m": round(float(route.distance[frames - 1] - route.distance[0]), 3),
        "pairs": [[i, j, round(float(np.linalg.norm(kitti[j, :3, 3] - kitti[i, :3, 3])), 4)] for i, j in pairs],
        "points_per_sweep": {"min": int(min(counts)), "mean": round(float(np.mean(counts)), 1),
                             "max": int(max(counts))},
        "triangles": int(len(scene.mesh.triangles)),
        "objects": scene.counts,
        "rays_per_sweep": config.lidar.columns * config.lidar.beams,
        "_seconds": time.perf_counter() - t0,  # (not stored: the manifest is the same on every run)
        "_counts": counts,
    }


def check_output_free(root: str | Path) -> None:
    """Raises FileExistsError if root already holds KITTI sequences or poses (the reader would mix them in)."""
    root = Path(root)
    for sub in ("sequences", "poses"):
        if (root / sub).is_dir() and any((root / sub).iterdir()):
            raise FileExistsError(f"{root / sub} is not empty: the KITTI reader would read its old sequences "
                                  "with the new ones; remove it or write elsewhere")


def _render_job(args) -> dict:
    root, seq, split, seed, index, frames, config, threads, pair_sweeps_only = args
    scene, route, streams = plan_sequence(split, seed, index, config)
    return render_sequence(root, seq, scene, route, streams, frames, config, threads, pair_sweeps_only)


@dataclass
class OutdoorSummary:
    """What a run produced; seconds are wall-clock of this run."""

    root: Path
    pairs: int
    requested: int
    sequences: int
    frames: int
    points_per_sweep: list[int] = field(default_factory=list)
    seconds: float = 0.0
    cpu_seconds: float = 0.0  # of this process (with workers > 1 the workers' time is not in it)

    def describe(self) -> str:
        pts = np.array(self.points_per_sweep or [0])
        return (f"{self.pairs}/{self.requested} pairs in {self.sequences} sequences, {self.frames} sweeps "
                f"({int(pts.mean())} points each, {int(pts.min())}-{int(pts.max())}), {self.seconds:.1f} s "
                f"(cpu {self.cpu_seconds:.1f} s) -> {self.root}")


def generate_kitti_set(out: str | Path, split: str, n_pairs: int, seed: int, config: OutdoorConfig | None = None,
                       workers: int = 1, threads: int = 1, name: str | None = None, progress=None,
                       pair_sweeps_only: bool = False) -> OutdoorSummary:
    """Generates n_pairs KITTI pairs (frames >= 10 m apart) of `split` into out/ in the KITTI odometry layout.

    Writes out/sequences/NN/{velodyne/*.bin, calib.txt, times.txt},
    out/poses/NN.txt and out/synth.json (the request, the config, per
    sequence its scene, frames, pairs and points per sweep). The same
    arguments give the same files. `amr eval --pairs out` reads it as KITTI.
    Refuses (FileExistsError) an out/ that already holds sequences or poses.
    pair_sweeps_only writes only the sweeps of paired frames (about a sixth
    of them; for training sets): `amr eval` reads such a folder the same.
    """
    if n_pairs < 1:
        raise ValueError("need at least one pair")
    check_output_free(out)
    config = config or OutdoorConfig()
    t0, c0 = time.perf_counter(), time.process_time()
    root = Path(out)
    entries: list[dict] = []
    jobs = []
    total = sequences = 0
    for index in range(max(4, n_pairs)):
        scene, route, streams = plan_sequence(split, seed, index, config)
        pairs = frame_pairs(route.poses)
        if not pairs:
            continue
        take = pairs[:n_pairs - total]
        frames = take[-1][1] + 1 if len(take) < len(pairs) else len(route.poses)
        seq = sequence_name(sequences)
        sequences += 1
        total += len(take)
        if workers <= 1:
            entries.append(render_sequence(root, seq, scene, route, streams, frames, config, threads,
                                           pair_sweeps_only))
            _report(progress, entries[-1], total, n_pairs)
        else:
            jobs.append((root, seq, split, seed, index, frames, config, threads, pair_sweeps_only))
        if total >= n_pairs:
            break
    if jobs:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers) as pool:
            done = 0
            for entry in pool.imap(_render_job, jobs):
                entries.append(entry)
                done += len(entry["pairs"])
                _report(progress, entry, done, n_pairs)
    counts = [c for e in entries for c in e.pop("_counts")]
    for e in entries:
        e.pop("_seconds")
    set_name = name or f"synth-kitti-{split}-s{seed}"
    manifest = {
        "format_version": FORMAT_VERSION,
        "generator": "amr.export.data.synth (outdoor)",
        "set": set_name,
        "layout": "KITTI odometry: sequences/NN/velodyne/NNNNNN.bin (float32 x, y, z, reflectance), "
                  "poses/NN.txt (camera 0 to world, 3x4 row-major), sequences/NN/calib.txt (Tr: velodyne to camera 0)",
        "pair_rule": f"from frame 0, each frame with the first later frame at >= {KITTI_MIN_DISTANCE_M} m "
                     "(camera centres), not chained (amr.io.pairsets.kitti_distance_pairs)",
        "split": split,
        "seed": seed,
        "sequence_seed_rule": "np.random.SeedSequence([SPLIT_CODES[split], seed, index, 0x0D0]), "
                              "SPLIT_CODES = {'train': 0x7A11, 'val': 0x7A12, 'test': 0x7A13}",
        "requested_pairs": n_pairs,
        "pairs": sum(len(e["pairs"]) for e in entries),
        "sweeps": len(counts),
        "sweeps_written": "paired frames only" if pair_sweeps_only else "all frames",
        "sequences": entries,
        "config": config.to_dict(),
    }
    root.mkdir(parents=True, exist_ok=True)
    (root / "synth.json").write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    return OutdoorSummary(root, manifest["pairs"], n_pairs, len(entries), len(counts), counts,
                          time.perf_counter() - t0, time.process_time() - c0)


def _report(progress, entry: dict, done: int, requested: int) -> None:
    if progress is not None:
        progress(f"sequence {entry['sequence']} ({entry['scene']}, {entry['layout']}): {entry['frames']} sweeps, "
                 f"{entry['length_m']:.0f} m, +{len(entry['pairs'])} pairs ({done}/{requested}), "
                 f"{entry['points_per_sweep']['mean']:.0f} points per sweep, {entry['_seconds']:.1f} s")

"""The generator: scenes -> walks -> fragments -> pairs at controlled overlap -> a pair set on disk.

`generate_pair_set` draws scenes 0, 1, 2, ... of a (split, seed), renders
`FragmentConfig.per_scene` fragments per scene (windows of `walks` hand-held
walks), estimates the overlap of every fragment pair of the scene, and fills
equal overlap bins between min and max overlap in scene order, computing the
exact overlap of each candidate before it is accepted, until every bin is
full or the scene budget is spent. Each scene's work depends only on its own
seed, so the output is the same with any number of workers.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from amr.io.pairsets import save_cloud_npy, write_pair_set

from .config import SynthConfig
from .pairs import OverlapBins, estimate_candidates, exact_overlaps, relative_transform
from .scene import build_scene
from .seeds import scene_id, scene_key, scene_streams
from .sensor import DepthDistortion, render_fragment
from .trajectory import fragment_windows, handheld_walk

FORMAT_VERSION = 1


@dataclass
class SceneFragments:
    """Fragments of one scene: points (N_k, 3) float32 in their own frames, poses fragment-to-scene."""

    scene_id: str
    key: tuple[int, int, int]
    indices: list[int]  # fragment numbers within the scene (rejected ones are skipped)
    points: list[np.ndarray]
    poses: list[np.ndarray]
    candidates: list[tuple[int, int, float]]  # positions into the lists above
    rooms: list[str]
    triangles: int
    seconds: float
    error: str | None = None  # why the scene was skipped


def scene_fragments(split: str, seed: int, index: int, config: SynthConfig, threads: int = 1) -> SceneFragments:
    """Builds scene `index` of (split, seed), walks it and renders its fragments."""
    t0 = time.perf_counter()
    fcfg = config.fragment
    sid = scene_id(split, seed, index)
    streams = scene_streams(split, seed, index, fcfg.per_scene)
    scene = build_scene(streams["layout"], config.scene, sid)
    raycaster = scene.mesh.raycasting_scene()
    distortion = (DepthDistortion.draw(streams["sensor"], config.sensor.distortion_rms)
                  if config.sensor.distortion_rms > 0 else None)
    n_walks = max(1, config.trajectory.walks)
    per_walk = [fcfg.per_scene // n_walks + (1 if w < fcfg.per_scene % n_walks else 0) for w in range(n_walks)]
    indices, points, poses = [], [], []
    k = 0
    for w in range(n_walks):
        walk = handheld_walk(scene, raycaster, streams["walk"], config.trajectory)
        starts = fragment_windows(streams["windows"], config.trajectory.duration, per_walk[w], fcfg.window)
        for start in starts:
            rng = streams["fragments"][k]
            k += 1
            if walk is None:
                continue
            cams = walk.poses(np.linspace(start, start + fcfg.window, fcfg.frames))
            fragment = render_fragment(raycaster, scene.mesh, cams, rng, config.sensor, fcfg, threads, distortion)
            if len(fragment.points) >= fcfg.min_points:
                indices.append(k - 1)
                points.append(fragment.points)
                poses.append(fragment.pose)
    candidates = estimate_candidates(points, poses, streams["windows"], config.pairs.overlap_radius,
                                     config.pairs.estimate_points) if len(points) > 1 else []
    return SceneFragments(sid, scene_key(split, seed, index), indices, points, poses, candidates,
                          scene.rooms, len(scene.mesh.triangles), time.perf_counter() - t0)


def _scene_job(args) -> SceneFragments:
    """One scene; a scene that fails is reported and skipped (the same one fails on every run)."""
    try:
        return scene_fragments(*args)
    except Exception as exc:  # noqa: BLE001 - one bad scene must not end a long run
        split, seed, index = args[:3]
        empty = SceneFragments(scene_id(split, seed, index), scene_key(split, seed, index), [], [], [], [], [], 0, 0.0)
        empty.error = f"{type(exc).__name__}: {exc}"
        return empty


@dataclass
class Summary:
    """What a run produced; `seconds` and `pairs_per_minute` are wall-clock figures of this run."""

    root: Path
    pairs: int
    requested: int
    scenes_drawn: int
    scenes_used: int
    fragments_written: int
    bin_edges: list[float]
    bin_counts: list[int]
    seconds: float
    cpu_seconds: float = 0.0  # of this process (with workers > 1 the workers' time is not in it)
    overlaps: list[float] = field(default_factory=list)

    @property
    def pairs_per_minute(self) -> float:
        return 60.0 * self.pairs / max(self.seconds, 1e-9)

    def describe(self) -> str:
        bins = ", ".join(f"[{a:.2f},{b:.2f}): {c}" for a, b, c in
                         zip(self.bin_edges[:-1], self.bin_edges[1:], self.bin_counts, strict=True))
        return (f"{self.pairs}/{self.requested} pairs from {self.scenes_used} scenes "
                f"({self.scenes_drawn} drawn), {self.fragments_written} fragments, {self.seconds:.1f} s "
                f"(cpu {self.cpu_seconds:.1f} s) = {self.pairs_per_minute:.1f} pairs/min -> {self.root}\n"
                f"  bins {bins}")


def _scene_iter(split, seed, config, threads, workers, budget):
    jobs = ((split, seed, i, config, threads) for i in range(budget))
    if workers <= 1:
        for job in jobs:
            yield _scene_job(job)
        return
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(workers) as pool:
        yield from pool.imap(_scene_job, jobs)


def generate_pair_set(
    out: str | Path,
    split: str,
    n_pairs: int,
    seed: int,
    min_overlap: float = 0.1,
    max_overlap: float = 0.9,
    config: SynthConfig | None = None,
    workers: int = 1,
    threads: int = 1,
    name: str | None = None,
    progress=None,
) -> Summary:
    """Generates n_pairs pairs of `split` with overlap uniform in [min_overlap, max_overlap] into out/.

    Writes out/pairs.json (the pair-set format, read by `amr eval`),
    out/fragments/<scene>/frag_XX.npy (float32, metres, each fragment once),
    out/fragments.json (each fragment's scene and pose in it) and
    out/synth.json (the request, the config, the bins). The same
    arguments give the same files. `progress` is called with a line of text
    per scene when given.
    """
    config = config or SynthConfig()
    t0, c0 = time.perf_counter(), time.process_time()
    root = Path(out)
    radius = config.pairs.overlap_radius
    bins = OverlapBins(min_overlap, max_overlap, n_pairs, config.pairs.bins, config.pairs.max_per_scene_bin)
    budget = max(8, math.ceil(config.pairs.max_scenes_factor * n_pairs))
    accepted: list[dict] = []
    written: dict[tuple[str, int], str] = {}
    fragments_meta: dict[str, dict] = {}
    scenes_drawn = scenes_used = 0
    skipped: list[dict] = []
    overlaps = []
    for frags in _scene_iter(split, seed, config, threads, workers, budget):
        scenes_drawn += 1
        used_here = 0
        trees: dict[int, cKDTree] = {}

        def tree(k, frags=frags, trees=trees):
            if k not in trees:
                trees[k] = cKDTree(frags.points[k])
            return trees[k]

        taken: set[frozenset] = set()
        for src, tgt, est in frags.candidates:
            if bins.full:
                break
            if frozenset((src, tgt)) in taken:
                continue
            if not bins.any_room_near(est, frags.scene_id, slack=0.05):
                continue
            T = relative_transform(frags.poses[src], frags.poses[tgt])
            ov, ov_t = exact_overlaps(frags.points[src], frags.points[tgt], T, radius, tree(src), tree(tgt))
            if not bins.has_room(ov, frags.scene_id):
                continue
            bins.add(ov, frags.scene_id)
            taken.add(frozenset((src, tgt)))
            paths = []
            for k in (src, tgt):
                key = (frags.scene_id, frags.indices[k])
                if key not in written:
                    written[key] = save_cloud_npy(root, f"fragments/{key[0]}/frag_{key[1]:02d}.npy", frags.points[k])
                    fragments_meta[written[key]] = {
                        "scene": frags.scene_id,
                        "fragment": frags.indices[k],
                        "points": int(len(frags.points[k])),
                        "pose_in_scene": np.round(frags.poses[k], 12).tolist(),
                    }
                paths.append(written[key])
            accepted.append({
                "id": f"{frags.scene_id}_{frags.indices[src]:02d}_{frags.indices[tgt]:02d}",
                "source": paths[0],
                "target": paths[1],
                "T_target_source": T,
                "overlap": round(float(ov), 6),
                "overlap_target": round(float(ov_t), 6),
                "scene": frags.scene_id,
                "split": split,
                "source_points": int(len(frags.points[src])),
                "target_points": int(len(frags.points[tgt])),
            })
            overlaps.append(float(ov))
            used_here += 1
        scenes_used += used_here > 0
        if frags.error is not None:
            skipped.append({"scene": frags.scene_id, "error": frags.error})
            if progress is not None:
                progress(f"scene {frags.scene_id}: skipped ({frags.error})")
        elif progress is not None:
            progress(f"scene {frags.scene_id}: {len(frags.points)} fragments, {len(frags.candidates)} candidates, "
                     f"+{used_here} pairs ({len(accepted)}/{n_pairs}), {frags.seconds:.1f} s")
        if bins.full:
            break
    set_name = name or f"synth-{split}-s{seed}"
    write_pair_set(root, accepted, set_name)
    manifest = {
        "format_version": FORMAT_VERSION,
        "generator": "amr.export.data.synth",
        "set": set_name,
        "split": split,
        "seed": seed,
        "scene_seed_rule": "np.random.SeedSequence([SPLIT_CODES[split], seed, index]), "
                           "SPLIT_CODES = {'train': 0x7A11, 'val': 0x7A12, 'test': 0x7A13}",
        "requested_pairs": n_pairs,
        "pairs": len(accepted),
        "min_overlap": min_overlap,
        "max_overlap": max_overlap,
        "overlap_definition": f"share of source points with a target point within {radius} m under the ground truth",
        "bin_edges": bins.edges.tolist(),
        "bin_quotas": bins.quotas.tolist(),
        "bin_counts": bins.counts.tolist(),
        "scenes_drawn": scenes_drawn,
        "scenes_used": scenes_used,
        "fragments": len(written),
        "skipped_scenes": skipped,
        "config": config.to_dict(),
    }
    (root / "synth.json").write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    fragments_doc = {
        "note": "pose_in_scene: fragment-to-scene (4x4, z up, floor at z = 0); "
                "T_target_source = inv(pose_target) @ pose_source",
        "fragments": fragments_meta,
    }
    (root / "fragments.json").write_text(json.dumps(fragments_doc, indent=1) + "\n", encoding="utf-8")
    return Summary(root, len(accepted), n_pairs, scenes_drawn, scenes_used, len(written),
                   bins.edges.tolist(), bins.counts.tolist(), time.perf_counter() - t0,
                   time.process_time() - c0, overlaps)

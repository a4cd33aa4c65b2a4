"""A synthetic scan sequence for `amr batch --map`: fragments along one hand-held walk through a
multi-room scene of the generator, in time order, plus one foreign scan (a fragment of another
scene) in the middle; the ground truth is written beside it.

    python bench/synth_sequence.py --out data/sequences/loop --scans 32 --seed 2024 [--spacing 5 --duration 180]

Writes OUT/scans/scan_NNN.npy (each in its own frame), OUT/truth.json ({"poses": {scan:
fragment-to-scene 4x4, or null for the foreign scan}}) and prints the consecutive overlaps (the
share of a scan's points within 3.75 cm of the next one's under the truth). The walk returns
through rooms it has crossed (a 180 s walk in a few rooms), so later scans see earlier places:
the loop closures the map can use. Validation data for the map, never training data: split "val".
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from amr.export.data.synth.config import SynthConfig  # noqa: E402
from amr.export.data.synth.scene import build_scene  # noqa: E402
from amr.export.data.synth.seeds import scene_streams  # noqa: E402
from amr.export.data.synth.sensor import render_fragment  # noqa: E402
from amr.export.data.synth.trajectory import handheld_walk  # noqa: E402
from amr.geometry import apply, invert  # noqa: E402

OVERLAP_RADIUS = 0.0375


def fragments_along_walk(seed: int, index: int, starts: np.ndarray, config: SynthConfig):
    """Fragments (points in their own frame, fragment-to-scene pose) of scene `index` at the
    given start times of its first walk; None where a fragment is too small."""
    streams = scene_streams("val", seed, index, len(starts))
    scene = build_scene(streams["layout"], config.scene, f"seq-{seed}-{index}")
    raycaster = scene.mesh.raycasting_scene()
    walk = handheld_walk(scene, raycaster, streams["walk"], config.trajectory)
    if walk is None:
        raise SystemExit(f"scene {index} of seed {seed} has no free floor; try another seed")
    fcfg = config.fragment
    out = []
    for start, rng in zip(starts, streams["fragments"], strict=True):
        cams = walk.poses(np.linspace(start, start + fcfg.window, fcfg.frames))
        fragment = render_fragment(raycaster, scene.mesh, cams, rng, config.sensor, fcfg)
        out.append((fragment.points, fragment.pose) if len(fragment.points) >= fcfg.min_points else None)
    return out, walk.duration


def pick_sequence(candidates: list, count: int, low: float = 0.1, high: float = 0.3, look_ahead: int = 12) -> list:
    """Up to `count` of the time-ordered candidate fragments, each overlapping the one before by
    low..high where the walk allows it: the earliest later fragment in that range, else (the
    walk jumped) the one of the next `look_ahead` nearest the middle of the range."""
    picked = [0]
    while len(picked) < count and picked[-1] + 1 < len(candidates):
        current = candidates[picked[-1]]
        ahead = range(picked[-1] + 1, min(picked[-1] + 1 + look_ahead, len(candidates)))
        overlaps = {j: overlap(current[0], candidates[j][0], invert(candidates[j][1]) @ current[1]) for j in ahead}
        inside = [j for j, o in overlaps.items() if low <= o <= high]
        picked.append(inside[0] if inside else min(overlaps, key=lambda j: abs(overlaps[j] - 0.5 * (low + high))))
    return [candidates[i] for i in picked]


def overlap(src: np.ndarray, tgt: np.ndarray, transform: np.ndarray) -> float:
    distances, _ = cKDTree(tgt).query(apply(transform, src), distance_upper_bound=OVERLAP_RADIUS)
    return float(np.mean(np.isfinite(distances)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--scans", type=int, default=32)
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--scene", type=int, default=0)
    parser.add_argument("--spacing", type=float, default=1.5,
                        help="seconds of walk between the candidate fragments the sequence is picked from")
    parser.add_argument("--duration", type=float, default=180.0, help="seconds of the walk")
    args = parser.parse_args()
    import dataclasses

    base = SynthConfig()
    config = base.with_(trajectory=dataclasses.replace(base.trajectory, duration=args.duration))
    starts = np.arange(0.0, args.duration - config.fragment.window, args.spacing)
    fragments, duration = fragments_along_walk(args.seed, args.scene, starts, config)
    kept = pick_sequence([f for f in fragments if f is not None], args.scans)
    foreign, _ = fragments_along_walk(args.seed + 1, args.scene, np.array([10.0]), config)
    if foreign[0] is None:
        raise SystemExit("the foreign fragment is empty; try another seed")
    middle = len(kept) // 2
    sequence = kept[:middle] + [(foreign[0][0], None)] + kept[middle:]
    scans = args.out / "scans"
    scans.mkdir(parents=True, exist_ok=True)
    truth = {}
    for number, (points, pose) in enumerate(sequence):
        name = f"scan_{number:03d}.npy"
        np.save(scans / name, points.astype(np.float32))
        truth[name] = None if pose is None else pose.tolist()
    (args.out / "truth.json").write_text(json.dumps({"poses": truth, "foreign": f"scan_{middle:03d}.npy"}, indent=1))
    overlaps = []
    real = [(p, t) for p, t in sequence if t is not None]
    for (a, pa), (b, pb) in zip(real, real[1:], strict=False):
        overlaps.append(overlap(a, b, invert(pb) @ pa))
    print(json.dumps({"scans": len(sequence), "candidates": len(fragments),
                      "foreign": f"scan_{middle:03d}.npy", "walk_s": duration,
                      "consecutive_overlap": {"min": min(overlaps), "median": float(np.median(overlaps)),
                                              "max": max(overlaps),
                                              "in_10_30": int(sum(0.1 <= o <= 0.3 for o in overlaps))}}, indent=1))


if __name__ == "__main__":
    main()

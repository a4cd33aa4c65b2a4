"""Statistics table and pictures for docs/DATA.md, from a generated pair set and the real Kinect frames.

    python -m amr.export.data.synth.report --set data/benchmarks/synth-match/val --img docs/img

prints a markdown table (synthetic fragments of the set, the real 7-Scenes
Kinect frames one by one, the same frames fused the 3DMatch way) and writes
synth_scenes.png, synth_fragments.png, synth_pairs.png and synth_vs_real.png.
Needs matplotlib for the pictures (`--no-img` skips them).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .config import FragmentConfig
from .stats import (
    REAL_DIR,
    fragment_statistics,
    real_kinect_fragment,
    real_kinect_frames,
    summarize,
)

ROWS = [
    ("points", "points at 2.5 cm", "{:.0f}"),
    ("bbox_diagonal_m", "bounding-box diagonal (m)", "{:.2f}"),
    ("extent_1_m", "principal extents 2σ (m)", None),
    ("median_range_m", "median distance to camera (m)", "{:.2f}"),
    ("planar_share", "planar share (variation < 0.02)", "{:.2f}"),
    ("curved_share", "clutter / edge share (variation > 0.08)", "{:.2f}"),
    ("median_variation", "median surface variation", "{:.4f}"),
    ("manhattan_share", "normals within 10° of 3 dominant axes", "{:.2f}"),
]

# 3DMatch fragments preprocessed at 2.5 cm (Predator / GeoTransformer data): about 25k points on
# average, as commonly quoted; approximate, not measured here (no 3DMatch fragment is reachable).
THREEDMATCH_POINTS = "≈25k (approx.)"


def _cell(summary: dict, key: str, fmt: str | None) -> str:
    if key == "extent_1_m":
        return " × ".join(f"{summary[k][2]:.2f}" for k in ("extent_1_m", "extent_2_m", "extent_3_m"))
    mean, p10, median, p90 = summary[key]
    if summary["points"][0] and len({p10, p90}) == 1:  # a single fragment
        return fmt.format(mean)
    return f"{fmt.format(median)} ({fmt.format(p10)}–{fmt.format(p90)})"


def statistics_table(set_dirs: list[Path], real_dir: Path = REAL_DIR, limit: int = 600) -> tuple[str, dict]:
    """The markdown table and the summaries behind it, over the fragments of the given sets."""
    files = [p for d in set_dirs for p in sorted(Path(d).glob("fragments/*/*.npy"))][:limit]
    synth = summarize([fragment_statistics(np.load(p)) for p in files])
    frames = summarize([fragment_statistics(p) for p in real_kinect_frames(real_dir)])
    fused, _ = real_kinect_fragment(real_dir)
    halves = [real_kinect_fragment(real_dir, frames=r)[0] for r in (range(8, 33), range(33, 58))]
    ours = FragmentConfig()
    fused_ours, _ = real_kinect_fragment(real_dir, tsdf={"voxel": ours.tsdf_voxel, "truncation": ours.tsdf_truncation,
                                                         "min_weight": ours.tsdf_min_weight})
    real = summarize([fragment_statistics(fused)])
    real_ours = summarize([fragment_statistics(fused_ours)])
    real_halves = summarize([fragment_statistics(h) for h in halves])
    head = ("| figure: median (10th–90th percentile) | synthetic fragments | real Kinect, single frames "
            "| real, 50 frames, 3DMatch fusion (6 mm TSDF) | real, 50 frames, our fusion (1 cm TSDF) "
            "| real, 25 + 25 frames, 3DMatch fusion | 3DMatch (literature) |")
    lines = [head, "|---|---|---|---|---|---|---|"]
    for key, label, fmt in ROWS:
        lit = THREEDMATCH_POINTS if key == "points" else "≤ 5.2 (3 m cube)" if key == "bbox_diagonal_m" else ""
        lines.append(f"| {label} | {_cell(synth, key, fmt)} | {_cell(frames, key, fmt)} | {_cell(real, key, fmt)} "
                     f"| {_cell(real_ours, key, fmt)} | {_cell(real_halves, key, fmt)} | {lit} |")
    lines.append(f"| fragments | {len(files)} | 5 | 1 | 1 | 2 | |")
    summaries = {"synthetic": synth, "real_frames": frames, "real_fused": real, "real_fused_ours": real_ours,
                 "real_halves": real_halves}
    return "\n".join(lines), summaries


def _poses(set_dirs: list[Path]) -> dict[str, np.ndarray]:
    """Absolute fragment path -> fragment-to-scene pose, over the sets."""
    out = {}
    for d in set_dirs:
        doc = json.loads((Path(d) / "fragments.json").read_text())
        out.update({str(Path(d) / path): np.array(meta["pose_in_scene"]) for path, meta in doc["fragments"].items()})
    return out


def pictures(set_dirs: list[Path], img_dir: Path, real_dir: Path = REAL_DIR) -> list[Path]:
    """Writes the four PNGs; returns their paths."""
    from . import figures
    from .config import SynthConfig
    from .scene import build_scene
    from .seeds import scene_streams
    from .trajectory import handheld_walk

    set_dirs, img_dir = [Path(d) for d in set_dirs], Path(img_dir)
    img_dir.mkdir(parents=True, exist_ok=True)
    manifest = json.loads((set_dirs[0] / "synth.json").read_text())
    poses = _poses(set_dirs)
    pairs = []
    for d in set_dirs:
        for p in json.loads((d / "pairs.json").read_text())["pairs"]:
            pairs.append({**p, "source": str(d / p["source"]), "target": str(d / p["target"])})
    first = [p for p in pairs if p["source"].startswith(str(set_dirs[0]))]
    out = []
    # scenes with their walks
    config = SynthConfig()
    scene_names = list(dict.fromkeys(p["scene"] for p in first))[:3]
    scenes, walks, casters = [], [], []
    for name in scene_names:
        index = int(name.rsplit("-", 1)[1])
        streams = scene_streams(manifest["split"], manifest["seed"], index, config.fragment.per_scene)
        scene = build_scene(streams["layout"], config.scene, name)
        caster = scene.mesh.raycasting_scene()
        scenes.append(scene)
        casters.append(caster)
        walks.append([handheld_walk(scene, caster, streams["walk"], config.trajectory)
                      for _ in range(config.trajectory.walks)])
    titles = [f"{n}: {', '.join(s.rooms)}" for n, s in zip(scene_names, scenes, strict=True)]
    out.append(figures.scene_figure(img_dir / "synth_scenes.png", scenes, walks, casters, titles))
    # fragments
    paths = list(poses)[:: max(1, len(poses) // 6)][:6]
    frags = [(np.load(p), poses[p], f"{Path(p).parent.name}/{Path(p).stem}: {len(np.load(p))} pts")
             for p in paths]
    out.append(figures.fragments_figure(img_dir / "synth_fragments.png", frags, cols=3))
    # pairs at high, medium and low overlap
    chosen = []
    for want in (0.85, 0.5, 0.2, 0.12):
        best = min(pairs, key=lambda p: abs(p["overlap"] - want))
        if best not in chosen:
            chosen.append(best)
    rows = []
    for p in chosen[:3]:
        src, tgt = np.load(p["source"]), np.load(p["target"])
        rows.append((src, tgt, np.array(p["T_target_source"]), poses[p["target"]],
                     f"{p['id']}  overlap {p['overlap']:.2f} / {p['overlap_target']:.2f}"))
    out.append(figures.pair_figure(img_dir / "synth_pairs.png", rows))
    # real against synthetic, same renderer
    fused, first_pose = real_kinect_fragment(real_dir)
    up = np.eye(4)
    up[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # 7-Scenes world has y down; show it z up
    sizes = {q: len(np.load(q)) for q in poses}
    similar = sorted(poses, key=lambda q: abs(sizes[q] - len(fused)))[:2]
    panels = [(fused, up @ first_pose, f"real: 7-Scenes redkitchen, 50 frames, TSDF ({len(fused)} pts)")]
    panels += [(np.load(q), poses[q], f"synthetic {Path(q).parent.name}/{Path(q).stem} ({sizes[q]} pts)")
               for q in similar]
    out.append(figures.fragments_figure(img_dir / "synth_vs_real.png", panels, cols=3))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m amr.export.data.synth.report", description=__doc__.split("\n")[0])
    parser.add_argument("--set", type=Path, action="append", required=True,
                        help="a generated pair set folder (repeat for several; scenes are drawn from the first)")
    parser.add_argument("--img", type=Path, default=Path("docs/img"), help="where the PNGs go")
    parser.add_argument("--real", type=Path, default=REAL_DIR, help="the 7-Scenes Kinect frames folder")
    parser.add_argument("--no-img", action="store_true", help="only the table")
    args = parser.parse_args(argv)
    table, _ = statistics_table(args.set, args.real)
    print(table)
    if not args.no_img:
        for path in pictures(args.set, args.img, args.real):
            print(f"wrote {path} ({path.stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

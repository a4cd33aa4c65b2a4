"""Pictures of the outdoor generator for docs/DATA.md: a town from above with its drive, and one sweep.

    python -m amr.export.data.synth.outdoor_figures --img docs/img [--split val --seed 2001 --index 0]

writes synth_outdoor_scene.png (the town ray-cast from above, coloured by
material and height, with the drive and its KITTI pair frames) and
synth_outdoor_sweep.png (one sweep seen from behind the car, coloured by
height, and from above, coloured by reflectance). Needs matplotlib. The
PNGs are palette-quantised to stay small.
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import numpy as np

from .figures import _pyplot, look_at, shaded_colors, splat
from .outdoor_config import (
    CAR_BODY,
    CAR_GLASS,
    FOLIAGE,
    GRASS,
    ROAD,
    SIDEWALK,
    TRUNK,
    OutdoorConfig,
)

_FLAT = {ROAD: (0.35, 0.35, 0.38), SIDEWALK: (0.72, 0.71, 0.68), GRASS: (0.55, 0.72, 0.45),
         FOLIAGE: (0.18, 0.52, 0.2), TRUNK: (0.45, 0.3, 0.15), CAR_BODY: (0.85, 0.2, 0.15),
         CAR_GLASS: (0.6, 0.15, 0.12)}


def _save(fig, path: Path, colours: int = 192) -> Path:
    """Saves a figure as a palette PNG (a fraction of the size of the RGB one)."""
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    image = Image.open(buf).convert("RGB").quantize(colours, method=Image.Quantize.MEDIANCUT)
    image.save(path, optimize=True)
    return Path(path)


def top_view(scene, resolution: float = 0.5) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """The scene ray-cast straight down: an RGB image (H, W, 3) and its extent (x0, x1, y0, y1)."""
    import open3d as o3d

    x0, x1, y0, y1 = scene.extent
    gx, gy = np.meshgrid(np.arange(x0, x1, resolution), np.arange(y0, y1, resolution))
    top = float(scene.mesh.vertices[:, 2].max()) + 1.0
    origin = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, top)], axis=1)
    rays = np.concatenate([origin, np.tile([0.0, 0.0, -1.0], (len(origin), 1))], axis=1).astype(np.float32)
    hit = scene.mesh.raycasting_scene().cast_rays(o3d.core.Tensor(rays), nthreads=1)
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    prim = hit["primitive_ids"].numpy()
    material = np.full(len(t), -1)
    material[ok] = scene.mesh.materials[prim[ok]]
    above = np.where(ok, top - t - scene.ground.height(origin[:, 0], origin[:, 1]), 0.0)
    plt = _pyplot()
    rgb = plt.get_cmap("magma")(np.clip(0.25 + above / 40.0, 0, 0.95))[:, :3]  # buildings, poles, signs
    for m, colour in _FLAT.items():
        rgb[material == m] = colour
    shade = 0.55 + 0.45 * np.abs(hit["primitive_normals"].numpy()[:, 2])
    rgb = rgb * np.where(ok, shade, 1.0)[:, None]
    rgb[~ok] = 1.0
    return rgb.reshape(gx.shape + (3,)), (x0, x1, y0, y1)


def scene_figure(path: Path, scene, route, pairs: list[tuple[int, int]], title: str) -> Path:
    """The town from above with the drive (red) and the frames of its KITTI pairs (white dots)."""
    plt = _pyplot()
    image, extent = top_view(scene)
    fig, ax = plt.subplots(figsize=(6.4, 6.4 * (extent[3] - extent[2]) / (extent[1] - extent[0]) + 0.4), dpi=110)
    ax.imshow(image, origin="lower", extent=extent, interpolation="nearest")
    xy = route.poses[:, :2, 3]
    ax.plot(xy[:, 0], xy[:, 1], color="red", lw=1.2)
    used = sorted({k for pair in pairs for k in pair})
    ax.scatter(xy[used, 0], xy[used, 1], s=7, c="white", edgecolors="black", linewidths=0.4, zorder=3)
    ax.plot(*xy[0], marker="o", color="yellow", markeredgecolor="black", ms=6)
    ax.set_title(title, fontsize=8)
    ax.set_xlabel("m", fontsize=7)
    ax.tick_params(labelsize=7)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def sweep_figure(path: Path, sweep, title: str) -> Path:
    """One sweep in the sensor frame: from behind and above the car (height), and from above (reflectance)."""
    plt = _pyplot()
    pts = sweep.points.astype(np.float64)
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.2), dpi=100)
    near = np.linalg.norm(pts[:, :2], axis=1) < 60.0
    colours = shaded_colors(pts[near], pts[near, 2], cmap="viridis")
    view = look_at(np.array([-22.0, -10.0, 16.0]), np.array([10.0, 0.0, -1.0]))
    axes[0].imshow(splat(pts[near], colours, view, size=(560, 400), fov_deg=70, radius_px=1))
    axes[0].set_title(f"{title}: from behind and above the car (within 60 m, coloured by height)", fontsize=8)
    axes[0].axis("off")
    refl = plt.get_cmap("plasma")(np.clip(sweep.reflectance / 0.5, 0, 1))[:, :3]
    top = look_at(np.array([0.0, -0.01, 130.0]), np.zeros(3), up=(0.0, 1.0, 0.0))
    axes[1].imshow(splat(pts, refl, top, size=(560, 400), fov_deg=50, radius_px=0, background=(0, 0, 0)))
    axes[1].set_title(f"from above (about 120 x 85 m), coloured by reflectance; {len(pts)} points", fontsize=8)
    axes[1].axis("off")
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    from .lidar import render_sweep
    from .outdoor import frame_pairs, plan_sequence

    parser = argparse.ArgumentParser(prog="python -m amr.export.data.synth.outdoor_figures",
                                     description="Pictures of an outdoor scene and one of its sweeps.")
    parser.add_argument("--img", type=Path, default=Path("docs/img"))
    parser.add_argument("--split", default="val")
    parser.add_argument("--seed", type=int, default=2001)
    parser.add_argument("--index", type=int, default=0, help="sequence index of the scene")
    parser.add_argument("--frame", type=int, default=40, help="frame of the drawn sweep")
    args = parser.parse_args(argv)
    config = OutdoorConfig()
    scene, route, streams = plan_sequence(args.split, args.seed, args.index, config)
    pairs = frame_pairs(route.poses)
    args.img.mkdir(parents=True, exist_ok=True)
    name = f"{scene.name} ({scene.layout})"
    scene_figure(args.img / "synth_outdoor_scene.png", scene, route, pairs,
                 f"{name}: {route.distance[-1] - route.distance[0]:.0f} m drive (red, start yellow), "
                 f"{len(route.poses)} frames, {len(pairs)} KITTI pairs (white)")
    frame = min(args.frame, len(route.poses) - 1)
    rng = np.random.default_rng(streams["sweeps"].spawn(frame + 1)[frame])
    sweep = render_sweep(scene.mesh.raycasting_scene(), scene.mesh, route.poses[frame], rng, config.lidar)
    sweep_figure(args.img / "synth_outdoor_sweep.png", sweep, f"{scene.name} frame {frame}")
    for name in ("synth_outdoor_scene.png", "synth_outdoor_sweep.png"):
        print(f"{args.img / name}: {(args.img / name).stat().st_size / 1024:.0f} KB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

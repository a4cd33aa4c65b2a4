"""Pictures of scenes, fragments and pairs for docs/DATA.md (matplotlib, off screen).

Fragments are drawn as point splats seen by a virtual camera, with a z-buffer,
coloured by height above the floor and shaded by their normals, so surfaces
read as surfaces; pairs overlay source and target in two colours under the
ground truth. matplotlib is needed only here (`pip install matplotlib`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .stats import local_pca


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera (4, 4) of a camera at eye looking at target (x right, y down, z forward)."""
    f = np.asarray(target, float) - np.asarray(eye, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(eye, float)
    return T


def splat(points: np.ndarray, colors: np.ndarray, world_to_cam: np.ndarray, size=(480, 360),
          fov_deg: float = 60.0, radius_px: int = 1, background=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Renders points (N, 3) with colours (N, 3) into an image (H, W, 3), nearest point wins per pixel."""
    w, h = size
    f = 0.5 * w / np.tan(np.deg2rad(fov_deg) / 2)
    p = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    keep = p[:, 2] > 0.05
    p, c = p[keep], colors[keep]
    u = np.round(f * p[:, 0] / p[:, 2] + w / 2).astype(int)
    v = np.round(f * p[:, 1] / p[:, 2] + h / 2).astype(int)
    image = np.tile(np.asarray(background, float), (h, w, 1))
    depth = np.full((h, w), np.inf)
    order = np.argsort(-p[:, 2])  # far first, near overwrite
    u, v, z, c = u[order], v[order], p[order, 2], c[order]
    r = max(0, int(radius_px))
    for du in range(-r, r + 1):
        for dv in range(-r, r + 1):
            uu, vv = u + du, v + dv
            ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            uu, vv, zz, cc = uu[ok], vv[ok], z[ok], c[ok]
            # later (nearer) writes win for repeated pixels in numpy fancy assignment
            closer = zz < depth[vv, uu] + 1e-9
            image[vv[closer], uu[closer]] = cc[closer]
            depth[vv[closer], uu[closer]] = zz[closer]
    return image


def shaded_colors(points: np.ndarray, height: np.ndarray, cmap: str = "viridis", light=(0.3, -0.5, 0.8),
                  base: np.ndarray | None = None) -> np.ndarray:
    """Per point colour: the colormap of height (or a base colour), times a Lambert term of its normal."""
    plt = _pyplot()
    _, normals = local_pca(points, k=12)
    light = np.asarray(light, float)
    light /= np.linalg.norm(light)
    lambert = 0.45 + 0.55 * np.abs(normals @ light)
    if base is None:
        lo, hi = np.percentile(height, [1, 99])
        rgb = plt.get_cmap(cmap)(np.clip((height - lo) / max(hi - lo, 1e-6), 0, 1))[:, :3]
    else:
        rgb = np.tile(np.asarray(base, float), (len(points), 1))
    return rgb * lambert[:, None]


def _viewpoint(points_world: np.ndarray, camera_world: np.ndarray, back: float = 1.2, lift: float = 0.9):
    """A viewpoint behind and above the scanning camera, looking at the cloud's centre."""
    centre = np.median(points_world, axis=0)
    d = centre - camera_world
    d[2] = 0
    d /= max(np.linalg.norm(d), 1e-6)
    eye = camera_world - back * d + np.array([0, 0, lift])
    return look_at(eye, centre)


def fragment_panel(ax, points: np.ndarray, pose: np.ndarray, title: str, up_axis: np.ndarray | None = None,
                   size=(420, 320)) -> None:
    """One fragment seen from behind its camera, in the gravity frame given by pose (fragment-to-world)."""
    world = points @ pose[:3, :3].T + pose[:3, 3]
    height = world[:, 2] if up_axis is None else points @ up_axis
    colors = shaded_colors(world, height)
    image = splat(world, colors, _viewpoint(world, pose[:3, 3]), size=size, fov_deg=70)
    ax.imshow(image)
    ax.set_title(title, fontsize=8)
    ax.axis("off")


def fragments_figure(path: Path, fragments: list[tuple[np.ndarray, np.ndarray, str]], cols: int = 3) -> Path:
    """A grid of fragment panels: each (points (N, 3), pose (4, 4) fragment-to-world, title)."""
    plt = _pyplot()
    rows = int(np.ceil(len(fragments) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.5 * rows), dpi=100)
    for ax, (pts, pose, title) in zip(np.atleast_1d(axes).ravel(), fragments, strict=False):
        fragment_panel(ax, pts, pose, title)
    for ax in np.atleast_1d(axes).ravel()[len(fragments):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def pair_figure(path: Path, pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, str]]) -> Path:
    """Pairs under the ground truth: each (source, target, T_target_source, target pose (4, 4), title).

    Left: seen from behind the target camera; right: from above. Source orange, target blue.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(len(pairs), 2, figsize=(7.0, 2.6 * len(pairs)), dpi=100, squeeze=False)
    for row, (src, tgt, T, pose_t, title) in enumerate(pairs):
        src_t = src @ T[:3, :3].T + T[:3, 3]
        world_s = src_t @ pose_t[:3, :3].T + pose_t[:3, 3]
        world_t = tgt @ pose_t[:3, :3].T + pose_t[:3, 3]
        both = np.concatenate([world_s, world_t])
        cols = np.concatenate([shaded_colors(world_s, world_s[:, 2], base=np.array([0.95, 0.55, 0.1])),
                               shaded_colors(world_t, world_t[:, 2], base=np.array([0.15, 0.4, 0.85]))])
        axes[row, 0].imshow(splat(both, cols, _viewpoint(both, pose_t[:3, 3], back=0.6, lift=0.8),
                                  size=(420, 320), fov_deg=80))
        axes[row, 0].set_title(title, fontsize=8)
        centre = np.median(both, axis=0)
        span = np.percentile(both[:, :2], 98, axis=0) - np.percentile(both[:, :2], 2, axis=0)
        height = 0.6 * max(span.max(), 1.0) / np.tan(np.deg2rad(30)) + 2.5
        top = look_at(centre + np.array([0.0, -0.01, height]), centre, up=(0.0, 1.0, 0.0))
        axes[row, 1].imshow(splat(both, cols, top, size=(420, 320), fov_deg=60, radius_px=1))
        axes[row, 1].set_title("top view (source orange, target blue)", fontsize=8)
        for ax in axes[row]:
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def scene_figure(path: Path, scenes: list, walks: list, raycasters: list, titles: list[str]) -> Path:
    """Top-down height maps of scenes (ceiling removed) with the walks drawn on them."""
    import open3d as o3d

    plt = _pyplot()
    fig, axes = plt.subplots(1, len(scenes), figsize=(3.4 * len(scenes), 3.2), dpi=100, squeeze=False)
    for ax, scene, walk_list, rc, title in zip(axes[0], scenes, walks, raycasters, titles, strict=True):
        x0, x1 = scene.plan_xs[0] - 0.3, scene.plan_xs[-1] + 0.3
        y0, y1 = scene.plan_ys[0] - 0.3, scene.plan_ys[-1] + 0.3
        res = 0.02
        xs, ys = np.arange(x0, x1, res), np.arange(y0, y1, res)
        gx, gy = np.meshgrid(xs, ys)
        top = min(scene.height - 0.02, 2.2)  # below most ceiling lamps
        origin = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, top)], axis=1)
        rays = np.concatenate([origin, np.tile([0.0, 0.0, -1.0], (len(origin), 1))], axis=1).astype(np.float32)
        hit = rc.cast_rays(o3d.core.Tensor(rays), nthreads=1)
        t = hit["t_hit"].numpy()
        n = hit["primitive_normals"].numpy()
        z = np.where(np.isfinite(t), top - t, np.nan).reshape(gx.shape)
        shade = (0.5 + 0.5 * np.abs(n[:, 2])).reshape(gx.shape)
        rgb = plt.get_cmap("viridis")(np.clip(z / 2.2, 0, 1))[..., :3] * np.nan_to_num(shade, nan=1.0)[..., None]
        rgb[np.isnan(z)] = 1.0
        ax.imshow(rgb, origin="lower", extent=(x0, x1, y0, y1))
        colours = {"window": "deepskyblue", "door": "orange", "passage": "orange", "entrance": "red"}
        for seg in scene.segments:
            pts = [(seg.c, seg.s0), (seg.c, seg.s1)] if seg.axis == 0 else [(seg.s0, seg.c), (seg.s1, seg.c)]
            (xa, ya), (xb, yb) = pts
            ax.plot([xa, xb], [ya, yb], color="black", lw=2.2, solid_capstyle="butt")
            for o in seg.openings:
                p = [(seg.c, o.start), (seg.c, o.end)] if seg.axis == 0 else [(o.start, seg.c), (o.end, seg.c)]
                ax.plot([p[0][0], p[1][0]], [p[0][1], p[1][1]], color=colours[o.kind], lw=2.2,
                        solid_capstyle="butt")
        for walk in walk_list:
            pos = walk.poses(np.linspace(0, walk.duration, 400))[:, :3, 3]
            ax.plot(pos[:, 0], pos[:, 1], color="red", lw=0.8)
        ax.set_title(title, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)

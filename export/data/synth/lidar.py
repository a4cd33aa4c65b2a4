"""A virtual spinning 64-beam LiDAR (Velodyne HDL-64E-like), ray-cast into a scene mesh.

Sensor frame as KITTI's velodyne frame: x forward, y left, z up, origin at
the sensor. Poses are sensor-to-scene (4, 4). One sweep is one revolution,
rendered from one pose (KITTI's odometry sweeps are motion-compensated too).

Per ray, in this order:
1. 64 lasers at fixed elevations (two blocks of 32, LidarConfig) fire at
   every azimuth step of the revolution (a random start phase per sweep);
2. cast from the sensor into the mesh (open3d, via `TriMesh.raycasting_scene`):
   the nearest surface hides everything behind it; no hit or beyond
   max_range: no return;
3. a ray that reaches the own car (`ego_boxes`) first returns nothing;
4. grazing incidence above max_incidence_deg: no return (growing chance
   from soft_incidence_deg); random drops (`dropout`, more with range:
   `dropout_far`) and per material (glass, car windows, foliage);
5. range noise along the ray (Gaussian, `range_noise_m`) plus a one-sided
   penetration for foliage; returns then closer than min_range or beyond
   max_range are dropped;
6. reflectance from the material, the incidence and a per-return jitter.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .mesh import TriMesh, rot_z
from .outdoor_config import LidarConfig


@dataclass
class Sweep:
    """points (N, 3) float32 in the sensor frame, reflectance (N,) float32 in [0, 1], ring (N,) laser index."""

    points: np.ndarray
    reflectance: np.ndarray
    ring: np.ndarray
    rays: int

    def records(self) -> np.ndarray:
        """(N, 4) float32 rows x, y, z, reflectance: a KITTI velodyne .bin's content."""
        return np.concatenate([self.points, self.reflectance[:, None]], axis=1).astype(np.float32)


def beam_elevations(cfg: LidarConfig) -> np.ndarray:
    """Elevations (beams,) of the lasers in degrees, from the top down."""
    upper = cfg.beams // 2
    return np.concatenate([np.linspace(*cfg.upper_block, upper), np.linspace(*cfg.lower_block, cfg.beams - upper)])


def sweep_directions(cfg: LidarConfig, phase_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions (columns * beams, 3) float64 in the sensor frame and their laser index (int16).

    Column-major as the sensor fires: all lasers at one azimuth, then the next
    azimuth; azimuths phase_deg + k * 360 / columns.
    """
    base, ring = _base_directions(cfg)
    if phase_deg == 0.0:
        return base.copy(), ring.copy()
    return base @ rot_z(np.deg2rad(phase_deg)).T, ring.copy()


@lru_cache(maxsize=8)
def _base_directions(cfg: LidarConfig) -> tuple[np.ndarray, np.ndarray]:
    elevation = np.deg2rad(beam_elevations(cfg))
    azimuth = np.deg2rad(np.arange(cfg.columns) * 360.0 / cfg.columns)
    el, az = np.meshgrid(elevation, azimuth)  # (columns, beams)
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
    ring = np.tile(np.arange(cfg.beams, dtype=np.int16), cfg.columns)
    dirs.setflags(write=False)
    ring.setflags(write=False)
    return dirs, ring


def box_entry(directions: np.ndarray, box: tuple[float, float, float, float, float, float]) -> np.ndarray:
    """Distance (R,) along unit rays from the origin to where they enter an axis-aligned box; inf if they miss it.

    A box below the origin whose footprint holds it (the own car under the
    sensor) can only be entered through its top face, which is cheap to test.
    """
    lo, hi = np.array(box[0::2]), np.array(box[1::2])
    if hi[2] < 0.0 and lo[0] < 0.0 < hi[0] and lo[1] < 0.0 < hi[1]:
        out = np.full(len(directions), np.inf)
        down = np.flatnonzero(directions[:, 2] < 0.0)
        t = hi[2] / directions[down, 2]
        x, y = t * directions[down, 0], t * directions[down, 1]
        inside = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
        out[down[inside]] = t[inside]
        return out
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / directions
        t0, t1 = lo * inv, hi * inv
    near = np.nanmax(np.minimum(t0, t1), axis=1)
    far = np.nanmin(np.maximum(t0, t1), axis=1)
    hit = far >= np.maximum(near, 0.0)
    return np.where(hit, np.maximum(near, 0.0), np.inf)


def _per_material(values: tuple[float, ...], n: int, default: float) -> np.ndarray:
    table = np.full(max(n, len(values)), default, dtype=np.float64)
    table[:len(values)] = values
    return table


def render_sweep(raycaster, mesh: TriMesh, pose: np.ndarray, rng: np.random.Generator, cfg: LidarConfig,
                 threads: int = 1) -> Sweep:
    """One revolution from the sensor-to-scene pose (4, 4): points in the sensor frame.

    raycaster: `mesh.raycasting_scene()` (built once per scene); the mesh's
    per-triangle materials pick the reflectance and the drop chances.
    """
    import open3d as o3d

    pose = np.asarray(pose, dtype=np.float64)
    dirs, ring = sweep_directions(cfg, rng.uniform(0.0, 360.0 / cfg.columns))
    world = dirs @ pose[:3, :3].T
    rays = np.concatenate([np.broadcast_to(pose[:3, 3], world.shape), world], axis=1).astype(np.float32)
    hit = raycaster.cast_rays(o3d.core.Tensor(rays), nthreads=threads)
    dist = hit["t_hit"].numpy().astype(np.float64)
    valid = np.isfinite(dist) & (dist <= cfg.max_range)
    for box in cfg.ego_boxes:
        valid &= ~(box_entry(dirs, box) < dist)
    idx = np.flatnonzero(valid)
    dist = dist[idx]
    prim = hit["primitive_ids"].numpy()[idx].astype(np.int64)
    n_mat = int(mesh.materials.max()) + 1 if len(mesh.materials) else 1
    material = mesh.materials[prim].astype(np.int64)
    normals = hit["primitive_normals"].numpy()[idx].astype(np.float64)
    cos = np.clip(np.abs(np.sum(normals * world[idx], axis=1)), 0.0, 1.0)
    incidence = np.rad2deg(np.arccos(cos))

    soft, hard = cfg.soft_incidence_deg, cfg.max_incidence_deg
    p_drop = np.clip((incidence - soft) / max(hard - soft, 1e-6), 0.0, 1.0)
    p_drop = 1.0 - (1.0 - p_drop) * (1.0 - cfg.dropout) * (1.0 - cfg.dropout_far * (dist / cfg.max_range) ** 2) * (
        1.0 - _per_material(cfg.material_dropout, n_mat, 0.0)[material])
    u = rng.random(len(idx))
    noise = rng.standard_normal((3, len(idx)))
    rng_dist = dist + cfg.range_noise_m * noise[0] + np.abs(noise[1]) * _per_material(
        cfg.material_depth_m, n_mat, 0.0)[material]
    keep = (u >= p_drop) & (incidence <= hard) & (rng_dist >= cfg.min_range) & (rng_dist <= cfg.max_range)
    points = (dirs[idx[keep]] * rng_dist[keep, None]).astype(np.float32)
    base = _per_material(cfg.material_reflectance, n_mat, 0.3)[material[keep]]
    reflectance = base * (0.6 + 0.4 * cos[keep]) * np.exp(0.15 * noise[2, keep])
    return Sweep(points, np.clip(reflectance, 0.0, 0.99).astype(np.float32), ring[idx[keep]], len(rays))

"""Hand-held scanning walks: where the operator stands and where the camera looks, over time.

A walk is a chain of waypoints on the free floor (straight legs checked on
the occupancy grid, or stand-and-pan stops), each with a camera height and a
look-at target (furniture, shelves, wall points) chosen among the targets
visible from it at a comfortable distance. Position, height and gaze (yaw unwrapped, pitch)
are interpolated monotonically (PCHIP) in time, so the camera moves smoothly and
never overshoots into furniture; a slow sway and a fast tremor are added to
yaw, pitch and roll, as a hand holds a Kinect.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator

from .config import TrajectoryConfig
from .scene import GRID, Scene


def look_rotation(forward: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Camera-to-scene rotations (T, 3, 3), optical axis along forward (T, 3), rolled by roll (T,) radians.

    Camera axes: x right, y down, z forward (scene z is up).
    """
    f = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(f, up)
    right /= np.maximum(np.linalg.norm(right, axis=-1, keepdims=True), 1e-9)
    down = np.cross(f, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x = c * right + s * down
    y = -s * right + c * down
    return np.stack([x, y, f], axis=-1)


@dataclass
class Walk:
    """A smooth hand-held camera path; `poses(t)` gives camera-to-scene transforms."""

    knot_times: np.ndarray
    positions: np.ndarray  # (K, 3)
    gaze: np.ndarray  # (K, 2) yaw (unwrapped) and pitch towards each waypoint's target, radians
    sway: np.ndarray  # (3, n, 3): yaw / pitch / roll  x  terms  x  (amplitude rad, frequency Hz, phase)
    pitch_limits: tuple[float, float]

    @property
    def duration(self) -> float:
        return float(self.knot_times[-1])

    def poses(self, times: np.ndarray) -> np.ndarray:
        times = np.clip(np.asarray(times, dtype=np.float64), 0.0, self.duration)
        pos = PchipInterpolator(self.knot_times, self.positions)(times)
        yaw, pitch = PchipInterpolator(self.knot_times, self.gaze)(times).T
        angles = []
        for k in range(3):
            amp, freq, phase = self.sway[k, :, 0], self.sway[k, :, 1], self.sway[k, :, 2]
            angles.append(np.sum(amp * np.sin(2 * np.pi * freq * times[:, None] + phase), axis=1))
        yaw = yaw + angles[0]
        pitch = np.clip(pitch + angles[1], *np.deg2rad(self.pitch_limits))
        forward = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=1)
        T = np.tile(np.eye(4), (len(times), 1, 1))
        T[:, :3, :3] = look_rotation(forward, angles[2])
        T[:, :3, 3] = pos
        return T


def _visible(raycaster, origin: np.ndarray, targets: np.ndarray) -> np.ndarray:
    import open3d as o3d

    rays = np.concatenate([np.tile(origin, (len(targets), 1)), targets - origin], axis=1).astype(np.float32)
    t = raycaster.cast_rays(o3d.core.Tensor(rays), nthreads=1)["t_hit"].numpy()
    return t > 0.93


def _segment_free(scene: Scene, a: np.ndarray, b: np.ndarray, free: np.ndarray) -> bool:
    n = max(2, int(np.linalg.norm(b - a) / (GRID / 2)))
    line = a[None, :] + np.linspace(0.0, 1.0, n)[:, None] * (b - a)[None, :]
    return bool(scene.is_walkable(line, free).all())


def handheld_walk(scene: Scene, raycaster, rng: np.random.Generator, cfg: TrajectoryConfig) -> Walk | None:
    """A walk of cfg.duration seconds through the scene; None if the scene has no free floor."""
    free = scene.free_floor(cfg.wall_clearance)
    cells = np.argwhere(free)
    if len(cells) == 0:
        return None
    free_xy = scene.grid_to_xy(cells)
    pos = free_xy[int(rng.integers(len(free_xy)))]
    times, positions, targets = [0.0], [], []

    def pick_target(p3: np.ndarray, prev_yaw: float | None = None, dt: float = 0.0) -> np.ndarray:
        pts = scene.interest_points
        dist = np.linalg.norm(pts - p3, axis=1)
        lo, hi = cfg.look_distance
        near = (dist >= lo) & (dist <= hi)
        if prev_yaw is not None:  # an operator pans at a limited rate
            yaw = np.arctan2(pts[:, 1] - p3[1], pts[:, 0] - p3[0])
            turn = np.abs((yaw - prev_yaw + np.pi) % (2 * np.pi) - np.pi)
            slow = near & (turn <= np.deg2rad(cfg.pan_rate_deg) * dt)
            near = slow if slow.sum() >= 3 else near
        near = np.flatnonzero(near)
        if len(near):
            cand = rng.permutation(near)[:48]
            vis = cand[_visible(raycaster, p3, pts[cand])]
            if len(vis):
                w = scene.interest_weights[vis]
                return pts[vis[int(rng.choice(len(vis), p=w / w.sum()))]] + rng.normal(0.0, 0.15, 3)
        a = rng.uniform(-np.pi, np.pi)
        return p3 + np.array([2.0 * np.cos(a), 2.0 * np.sin(a), -0.8])

    p3 = np.array([pos[0], pos[1], rng.uniform(*cfg.camera_height)])
    positions.append(p3)
    targets.append(pick_target(p3))
    while times[-1] < cfg.duration:
        moved = False
        if rng.random() >= cfg.pause_probability:
            d = np.linalg.norm(free_xy - pos, axis=1)
            cand = np.flatnonzero((d >= cfg.leg_length[0]) & (d <= cfg.leg_length[1]))
            for c in rng.permutation(cand)[:20]:
                if _segment_free(scene, pos, free_xy[c], free):
                    dt = d[c] / rng.uniform(*cfg.walk_speed)
                    pos = free_xy[c]
                    moved = True
                    break
        if not moved:  # stand and pan: a small shuffle, a new target
            step = pos + rng.normal(0.0, 0.08, 2)
            if scene.is_walkable(step[None], free)[0]:
                pos = step
            dt = rng.uniform(2.0, 5.0)
        times.append(times[-1] + max(dt, 1.0))
        p3 = np.array([pos[0], pos[1], rng.uniform(*cfg.camera_height)])
        prev = targets[-1] - positions[-1]
        positions.append(p3)
        targets.append(pick_target(p3, float(np.arctan2(prev[1], prev[0])), times[-1] - times[-2]))
    sway = np.zeros((3, 5, 3))
    for k, scale in enumerate((1.0, 0.6, 0.35)):  # yaw, pitch, roll
        sway[k, :2, 0] = np.deg2rad(cfg.sway_deg * scale) * rng.uniform(0.3, 1.0, 2)
        sway[k, :2, 1] = rng.uniform(0.04, 0.2, 2)
        sway[k, 2:, 0] = np.deg2rad(cfg.tremor_deg) * rng.uniform(0.3, 1.0, 3)
        sway[k, 2:, 1] = rng.uniform(1.0, 6.0, 3)
        sway[k, :, 2] = rng.uniform(0, 2 * np.pi, 5)
    if rng.random() < 0.5:  # some operators hold the camera with a steady roll
        sway[2, 0, 1] = 0.0
        sway[2, 0, 2] = np.pi / 2
    fwd = np.array(targets) - np.array(positions)
    yaw = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
    pitch = np.arctan2(fwd[:, 2], np.linalg.norm(fwd[:, :2], axis=1))
    gaze = np.stack([yaw, pitch], axis=1)
    return Walk(np.array(times), np.array(positions), gaze, sway, cfg.pitch_deg)


def fragment_windows(rng: np.random.Generator, duration: float, n: int, window: float,
                     max_group: int = 4, max_gap: float = 0.5) -> np.ndarray:
    """n start times (ascending) of non-overlapping windows of the given length over a walk.

    Windows come in runs of 1..max_group with gaps of at most max_gap seconds
    inside a run (neighbours in a run overlap much, as consecutive 3DMatch
    fragments do), the runs spread at random over the walk (pairs across runs
    overlap little or not at all).
    """
    sizes = []
    while sum(sizes) < n:
        sizes.append(int(min(rng.integers(1, max_group + 1), n - sum(sizes))))
    inner = [rng.uniform(0.0, max_gap, size - 1) for size in sizes]
    lengths = np.array([size * window + gaps.sum() for size, gaps in zip(sizes, inner, strict=True)])
    free = duration - lengths.sum()
    if free <= 0:
        raise ValueError(f"a walk of {duration:.1f} s cannot hold {n} windows of {window:.2f} s")
    spacing = rng.dirichlet(np.ones(len(sizes) + 1)) * free
    starts, t = [], 0.0
    for size, gaps, space in zip(sizes, inner, spacing[:-1], strict=True):
        t += space
        for k in range(size):
            starts.append(t)
            t += window + (gaps[k] if k < size - 1 else 0.0)
    return np.array(starts)

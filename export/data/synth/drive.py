"""A car driving through an outdoor scene: a route on the street grid, a smooth lane path, sensor poses.

The route is a walk on the grid of intersections (straight on, or a left or
right turn, never back). The car keeps to the right lane, 1.75 m right of
the centre line, and takes each corner on a circular arc; it wanders slowly
inside the lane, slows down in turns, and its body follows the ground's
slope with a little suspension roll and pitch. Frames come every 1-2 m of
driving (10 Hz at 36-72 km/h). Poses are sensor-to-scene (4, 4), the sensor
`LidarConfig.height` above the road, x forward, y left, z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh import rot_x, rot_y
from .outdoor_config import DriveConfig
from .outdoor_scene import StreetScene, ground_frame

_DIRECTIONS = ((1, 0), (0, 1), (-1, 0), (0, -1))  # along +x, +y, -x, -y on the grid


@dataclass
class Drive:
    """poses (F, 4, 4) sensor-to-scene, distance (F,) metres driven at each frame, the route's grid nodes."""

    poses: np.ndarray
    distance: np.ndarray
    route: list[tuple[int, int]]
    path: np.ndarray  # (M, 2) the lane path (without the wander), for figures


def grid_route(scene: StreetScene, rng: np.random.Generator, length: float, turn_probability: float
               ) -> list[tuple[int, int]]:
    """Intersections (i, j) of a drive of at least `length` metres along the streets."""
    nx, ny = len(scene.streets[0]), len(scene.streets[1])

    def inside(node):
        return 0 <= node[0] < nx and 0 <= node[1] < ny

    node = (int(rng.integers(nx)), int(rng.integers(ny)))
    options = [d for d in range(4) if inside((node[0] + _DIRECTIONS[d][0], node[1] + _DIRECTIONS[d][1]))]
    heading = int(rng.choice(options))
    route, driven = [node], 0.0
    while driven < length:
        ahead = [(heading + t) % 4 for t in (0, 1, 3)]  # straight, left, right
        ok = [d for d in ahead if inside((node[0] + _DIRECTIONS[d][0], node[1] + _DIRECTIONS[d][1]))]
        if not ok:
            raise ValueError("the street grid needs two streets per axis")
        if ok[0] == heading and (len(ok) == 1 or rng.random() >= turn_probability):
            heading = ok[0]
        else:
            turns = [d for d in ok if d != heading] or ok
            heading = int(rng.choice(turns))
        nxt = (node[0] + _DIRECTIONS[heading][0], node[1] + _DIRECTIONS[heading][1])
        driven += float(np.linalg.norm(scene.node(*nxt) - scene.node(*node)))
        route.append(nxt)
        node = nxt
    return route


def lane_path(scene: StreetScene, route: list[tuple[int, int]], rng: np.random.Generator,
              turn_radius: tuple[float, float], spacing: float = 0.5) -> np.ndarray:
    """Points (M, 2) about `spacing` apart along the right lane of the route, corners rounded by arcs."""
    nodes = np.array([scene.node(*n) for n in route])
    dirs = np.diff(nodes, axis=0)
    lengths = np.linalg.norm(dirs, axis=1)
    dirs = dirs / lengths[:, None]
    right = np.stack([dirs[:, 1], -dirs[:, 0]], axis=1)
    offset = scene.lane_width / 2
    pieces = [nodes[0] + offset * right[0]]

    def line_to(p):
        a = pieces[-1]
        n = max(1, int(np.ceil(np.linalg.norm(p - a) / spacing)))
        pieces.extend(a + (p - a) * (k / n) for k in range(1, n + 1))

    for k in range(1, len(nodes) - 1):
        d_in, d_out = dirs[k - 1], dirs[k]
        if abs(d_in @ d_out) > 0.5:  # straight on
            continue
        corner = nodes[k] + offset * (right[k - 1] + right[k])
        r = min(rng.uniform(*turn_radius), 0.45 * lengths[k - 1], 0.45 * lengths[k])
        a, b = corner - r * d_in, corner + r * d_out
        centre = a + r * d_out
        line_to(a)
        a0 = np.arctan2(*(a - centre)[::-1])
        delta = (np.arctan2(*(b - centre)[::-1]) - a0 + np.pi) % (2 * np.pi) - np.pi
        n = max(2, int(np.ceil(abs(delta) * r / spacing)))
        angles = a0 + delta * np.arange(1, n + 1) / n
        pieces.extend(centre + r * np.stack([np.cos(angles), np.sin(angles)], axis=1))
    line_to(nodes[-1] + offset * right[-1])
    return np.array(pieces)


def _waves(rng: np.random.Generator, amplitude: float, wavelengths: tuple[float, float], n: int = 3):
    """A smooth random function of distance, |f| <= amplitude."""
    amp = rng.dirichlet(np.ones(n)) * amplitude
    lam = rng.uniform(*wavelengths, n)
    phase = rng.uniform(0, 2 * np.pi, n)

    def f(s):
        s = np.asarray(s, dtype=np.float64)[..., None]
        return np.sum(amp * np.sin(2 * np.pi * s / lam + phase), axis=-1)

    return f


def drive(scene: StreetScene, rng: np.random.Generator, cfg: DriveConfig, sensor_height: float) -> Drive:
    """Sensor poses of one drive of cfg.length metres through the scene."""
    route = grid_route(scene, rng, cfg.length + 5.0, cfg.turn_probability)
    path = lane_path(scene, route, rng, cfg.turn_radius)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s_path = np.concatenate([[0.0], np.cumsum(seg)])
    heading = np.unwrap(np.arctan2(*np.gradient(path, axis=0).T[::-1]))
    curvature = np.abs(np.gradient(heading, s_path))
    window = max(1, int(8.0 / 0.5))  # slow down from 8 m before a turn to 8 m after
    turning = np.array([curvature[max(0, k - window):k + window + 1].max() for k in range(len(curvature))])
    speed = _waves(rng, 0.5, (80.0, 300.0))
    wander = _waves(rng, cfg.wander_m, (25.0, 120.0))
    roll = _waves(rng, np.deg2rad(cfg.suspension_deg), (4.0, 30.0))
    pitch = _waves(rng, np.deg2rad(cfg.suspension_deg), (4.0, 30.0))
    lo, hi = cfg.step
    distance = [rng.uniform(0.0, 5.0)]
    while True:
        s = distance[-1]
        slow = np.clip(np.interp(s, s_path, turning) * 8.0, 0.0, 1.0)
        step = lo + (hi - lo) * (0.5 + speed(s)) * (1.0 - slow)
        if s + step > min(cfg.length, s_path[-1]):
            break
        distance.append(s + float(step))
    distance = np.array(distance)
    xy = np.stack([np.interp(distance, s_path, path[:, 0]), np.interp(distance, s_path, path[:, 1])], axis=1)
    yaw = np.interp(distance, s_path, heading)
    lateral = wander(distance)
    xy = xy + lateral[:, None] * np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    yaw = yaw + np.arctan(np.gradient(lateral, distance)) if len(distance) > 1 else yaw
    poses = np.tile(np.eye(4), (len(distance), 1, 1))
    for k, ((x, y), psi, s) in enumerate(zip(xy, yaw, distance, strict=True)):
        R = ground_frame(scene.ground, x, y, psi) @ rot_x(float(roll(s))) @ rot_y(float(pitch(s)))
        poses[k, :3, :3] = R
        poses[k, :3, 3] = np.array([x, y, float(scene.ground.height(x, y))]) + R[:, 2] * sensor_height
    return Drive(poses, distance, route, path)

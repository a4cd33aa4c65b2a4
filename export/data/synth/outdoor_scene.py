"""Procedural outdoor scenes: a grid of streets on sloped ground, blocks of buildings or a campus, cars, poles, trees.

A scene is a rectangle of `extent`, crossed by straight streets along x and
along y (two lanes, parking lanes on some sides). The ground is a height
field (an overall slope plus smooth hills and dips, `Ground`); the road
follows it, and the blocks between the streets stand a curb higher. Two
layouts:

- street: buildings in a row along each sidewalk (small setbacks and gaps,
  some with pilasters, floor bands and windows recessed between them, some
  with a smaller storey set back on top), parked cars on the parking lanes,
  street lights, signs, street trees, bins and bollards;
- campus: fewer, larger buildings set back on lawns (some turned), lamp
  posts, many trees and hedges, low walls, fewer parked cars.

Trees are noisy clutter on purpose: a trunk and a crown of small jittered
low-poly blobs the beams partly pass between. Everything is built from the
indoor generator's primitives (mesh.MeshBuilder) and ray-cast the same way.
Coordinates: metres, z up; x, y span the scene from (0, 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .mesh import MeshBuilder, TriMesh, rot_x, rot_z
from .outdoor_config import (
    CAR_BODY,
    CAR_GLASS,
    FACADE,
    FOLIAGE,
    GLASS,
    GRASS,
    METAL,
    ROAD,
    SIDEWALK,
    SIGN,
    TRUNK,
    StreetConfig,
)


@dataclass(frozen=True)
class Ground:
    """Road height z = slope . (x, y) + sum of Gaussian bumps (K, 4): centre x, centre y, amplitude, radius."""

    slope: tuple[float, float]
    bumps: np.ndarray

    def height(self, x, y) -> np.ndarray:
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        z = self.slope[0] * x + self.slope[1] * y
        for cx, cy, amp, rad in self.bumps:
            z = z + amp * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2.0 * rad * rad))
        return z

    def normal(self, x, y) -> np.ndarray:
        """Unit up-normals (..., 3) of the ground at (x, y)."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        gx = np.full_like(x, self.slope[0])
        gy = np.full_like(y, self.slope[1])
        for cx, cy, amp, rad in self.bumps:
            e = amp * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2.0 * rad * rad)) / (rad * rad)
            gx = gx - e * (x - cx)
            gy = gy - e * (y - cy)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


def ground_frame(ground: Ground, x: float, y: float, yaw: float) -> np.ndarray:
    """Rotation (3, 3) of something standing on the ground at (x, y), heading yaw: x forward, z the ground normal."""
    n = ground.normal(x, y)
    heading = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    forward = heading - (heading @ n) * n
    forward /= np.linalg.norm(forward)
    return np.stack([forward, np.cross(n, forward), n], axis=1)


@dataclass(frozen=True)
class Street:
    """A straight street: centre line x = c (axis 0, running along y) or y = c (axis 1, running along x)."""

    axis: int
    c: float
    width: float  # curb to curb
    parking: tuple[bool, bool]  # a parking lane on the low side, on the high side
    sidewalk: float

    @property
    def lo(self) -> float:
        return self.c - self.width / 2

    @property
    def hi(self) -> float:
        return self.c + self.width / 2


@dataclass
class StreetScene:
    """A generated town: the mesh, its ground, the streets the car drives on, and what was placed."""

    name: str
    layout: str  # "street" | "campus"
    mesh: TriMesh
    ground: Ground
    streets: tuple[list[Street], list[Street]]  # along y (axis 0, by x), along x (axis 1, by y)
    extent: tuple[float, float, float, float]  # x0, x1, y0, y1
    lane_width: float
    footprints: list[np.ndarray] = field(default_factory=list)  # (4, 2) building corners
    counts: dict = field(default_factory=dict)

    def node(self, i: int, j: int) -> np.ndarray:
        """The intersection of street i along y with street j along x, (2,)."""
        return np.array([self.streets[0][i].c, self.streets[1][j].c])


def _height_grid(builder: MeshBuilder, rect, cell: float, height, material) -> None:
    """A grid mesh over rect (x0, x1, y0, y1) with vertex heights height(x, y); material(xc, yc) per cell."""
    x0, x1, y0, y1 = rect
    nx, ny = max(1, int(np.ceil((x1 - x0) / cell))), max(1, int(np.ceil((y1 - y0) / cell)))
    xs, ys = np.linspace(x0, x1, nx + 1), np.linspace(y0, y1, ny + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    verts = np.stack([gx.ravel(), gy.ravel(), height(gx.ravel(), gy.ravel())], axis=1)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    a = (i * (ny + 1) + j).ravel()
    b, c, d = a + ny + 1, a + ny + 2, a + 1
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    centres = np.concatenate([verts[[a, b, c, d]].mean(0)] * 2)
    mats = np.asarray(material(centres[:, 0], centres[:, 1]))
    for m in np.unique(mats):
        builder.add(verts, tris[mats == m], int(m))


def _curb(builder: MeshBuilder, p0, p1, ground: Ground, top: float, cell: float) -> None:
    """A vertical strip along p0 -> p1 from `top` above the road down below it (the curb face)."""
    n = max(1, int(np.ceil(np.linalg.norm(np.subtract(p1, p0)) / cell)))
    line = np.asarray(p0, float) + np.linspace(0.0, 1.0, n + 1)[:, None] * np.subtract(p1, p0)
    h = ground.height(line[:, 0], line[:, 1])
    verts = np.concatenate([np.c_[line, h + top], np.c_[line, h - 0.1]])
    k = np.arange(n)
    tris = np.concatenate([np.stack([k, k + 1, n + 2 + k], 1), np.stack([k, n + 2 + k, n + 1 + k], 1)])
    builder.add(verts, tris, SIDEWALK)


# ------------------------------------------------------------------ objects


def building(rng: np.random.Generator, width: float, depth: float, height: float, cfg: StreetConfig) -> MeshBuilder:
    """A building in its own frame: footprint centred at the origin, front facade at y = -depth / 2, z from 0."""
    b = MeshBuilder()
    relief = rng.random() < cfg.relief_probability and width > 6 and height > 4
    r = rng.uniform(0.2, 0.45) if relief else 0.0
    b.box_between((-width / 2, -depth / 2 + r, 0.0), (width / 2, depth / 2, height), FACADE)
    if relief:  # pilasters and floor bands; windows recessed between them
        floor = rng.uniform(3.0, 3.8)
        bay = rng.uniform(2.4, 4.5)
        n_bays = max(1, int(width / bay))
        bay = width / n_bays
        pw, bh = rng.uniform(0.35, 0.7), rng.uniform(0.3, 0.6)
        y = -depth / 2 + r / 2
        for k in range(n_bays + 1):
            x = np.clip(-width / 2 + k * bay, -width / 2 + pw / 2, width / 2 - pw / 2)
            b.box((x, y, height / 2), (pw, r, height), material=FACADE)
        n_floors = max(1, int(height / floor))
        for k in range(1, n_floors + 1):
            z = min(k * floor, height - bh / 2)
            b.box((0.0, y, z), (width, r, bh), material=FACADE)
        if rng.random() < 0.7:  # glass panes in the recesses
            inset = r * rng.uniform(0.3, 0.8)
            for k in range(n_floors):
                z0, z1 = k * floor + bh / 2 + 0.3, min((k + 1) * floor - bh / 2, height) - 0.2
                if z1 - z0 < 0.6:
                    continue
                for q in range(n_bays):
                    x0, x1 = -width / 2 + q * bay + pw / 2 + 0.15, -width / 2 + (q + 1) * bay - pw / 2 - 0.15
                    if x1 - x0 > 0.5:
                        b.box_between((x0, -depth / 2 + inset, z0), (x1, -depth / 2 + inset + 0.04, z1), GLASS)
    if rng.random() < cfg.upper_setback_probability and height > 8:
        front, side = rng.uniform(2.0, 5.0), rng.uniform(0.5, 3.0)
        top = rng.uniform(3.0, 9.0)
        if width - 2 * side > 4 and depth - front > 4:
            b.box_between((-width / 2 + side, -depth / 2 + front, height), (width / 2 - side, depth / 2 - 0.5,
                                                                            height + top), FACADE)
    return b


def car(rng: np.random.Generator, segments: int) -> tuple[MeshBuilder, float, float]:
    """A parked car or van in its own frame (x along its length, on the ground at z = 0); (mesh, length, width)."""
    b = MeshBuilder()
    van = rng.random() < 0.15
    length = rng.uniform(4.8, 5.6) if van else rng.uniform(3.8, 4.9)
    width = rng.uniform(1.7, 2.0)
    wheel = rng.uniform(0.3, 0.36)
    if van:
        b.box_between((-length / 2, -width / 2, 0.3), (length / 2, width / 2, rng.uniform(1.9, 2.3)), CAR_BODY)
        b.box_between((length / 2 - 0.01, -width / 2 + 0.1, 1.1), (length / 2 + 0.02, width / 2 - 0.1, 1.8), CAR_GLASS)
    else:
        body_top = rng.uniform(0.9, 1.1)
        b.box_between((-length / 2, -width / 2, 0.3), (length / 2, width / 2, body_top), CAR_BODY)
        cabin = length * rng.uniform(0.45, 0.6)
        x0 = -length / 2 + rng.uniform(0.5, 0.9)
        b.box_between((x0, -width / 2 + 0.08, body_top), (x0 + cabin, width / 2 - 0.08,
                                                          body_top + rng.uniform(0.4, 0.55)), CAR_GLASS)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.cylinder((sx * (length / 2 - 0.8), sy * (width / 2 - 0.12) - 0.11, wheel), wheel, 0.22, segments,
                       rotation=rot_x(-np.pi / 2), material=CAR_BODY)
    return b, length, width


def street_light(rng: np.random.Generator, reach: float, segments: int) -> MeshBuilder:
    """A lamp post at the origin whose arm reaches along +x."""
    b = MeshBuilder()
    h = rng.uniform(6.0, 9.0)
    b.cylinder((0.0, 0.0, 0.0), rng.uniform(0.09, 0.14), h, segments, radius_top=0.07, material=METAL)
    b.box((reach / 2, 0.0, h - 0.1), (reach, 0.12, 0.12), material=METAL)
    b.box((reach, 0.0, h - 0.2), (0.6, 0.3, 0.15), material=METAL)
    return b


def sign(rng: np.random.Generator, segments: int) -> MeshBuilder:
    """A traffic sign at the origin, its plate facing -y."""
    b = MeshBuilder()
    h = rng.uniform(2.2, 3.0)
    b.cylinder((0.0, 0.0, 0.0), 0.035, h, 6, material=METAL)
    s = rng.uniform(0.5, 0.8)
    if rng.random() < 0.5:
        b.cylinder((0.0, -0.05, h), s / 2, 0.03, segments, rotation=rot_x(np.pi / 2), material=SIGN)
    else:
        b.box((0.0, -0.06, h), (s, 0.03, s), material=SIGN)
    return b


def tree(rng: np.random.Generator, cfg: StreetConfig, scale: float = 1.0) -> MeshBuilder:
    """A tree at the origin: a trunk and a crown of jittered low-poly blobs (noisy clutter)."""
    b = MeshBuilder()
    trunk_h = rng.uniform(1.8, 4.0) * scale
    b.cylinder((0.0, 0.0, 0.0), rng.uniform(0.12, 0.3) * scale, trunk_h + 0.5, 7, radius_top=0.08,
               material=TRUNK)
    radii = np.array([rng.uniform(1.5, 4.0), 0.0, rng.uniform(1.5, 4.0)]) * scale
    radii[1] = radii[0] * rng.uniform(0.8, 1.2)
    centre = np.array([0.0, 0.0, trunk_h + 0.7 * radii[2]])
    blobs = int(rng.integers(cfg.crown_blobs[0], cfg.crown_blobs[1] + 1))
    for _ in range(blobs):
        d = rng.normal(size=3)
        d *= rng.random() ** (1 / 3) / np.linalg.norm(d)
        size = rng.uniform(0.25, 0.55) * radii.mean() * rng.uniform(0.6, 1.4, 3)
        b.ellipsoid(centre + 0.8 * d * radii, size, rot_z(rng.uniform(0, np.pi)), FOLIAGE, int(rng.random() < 0.5))
    return b


def bush(rng: np.random.Generator, length: float, height: float) -> MeshBuilder:
    """A hedge or shrub along x from the origin: a row of blobs."""
    b = MeshBuilder()
    n = max(1, int(length / 0.8))
    for k in range(n):
        c = np.array([(k + 0.5) * length / n, rng.normal(0, 0.1), height * rng.uniform(0.4, 0.6)])
        b.ellipsoid(c, np.array([0.6, 0.5, height * 0.55]) * rng.uniform(0.7, 1.3, 3), rot_z(rng.uniform(0, np.pi)),
                    FOLIAGE, 0)
    return b


# ------------------------------------------------------------------- layout


def _streets(rng: np.random.Generator, cfg: StreetConfig, campus: bool, axis: int) -> tuple[list[Street], float]:
    n = int(rng.integers(cfg.streets[0], cfg.streets[1] + 1))
    c = rng.uniform(*cfg.margin)
    streets = []
    for k in range(n):
        if k:
            c += rng.uniform(*cfg.block_length) * (1.25 if campus else 1.0)
        park = tuple(bool(v) for v in rng.random(2) < cfg.parking_probability * (0.4 if campus else 1.0))
        width = 2 * cfg.lane_width + cfg.parking_width * sum(park) + rng.uniform(0.0, 1.0)
        streets.append(Street(axis, c, width, park, rng.uniform(*cfg.sidewalk_width)))
    return streets, c + rng.uniform(*cfg.margin)


def _blocks(streets_x: list[Street], streets_y: list[Street], extent) -> list[tuple]:
    """Block rectangles (x0, x1, y0, y1) between the streets, with the streets on each side (or None)."""
    x0, x1, y0, y1 = extent
    xcuts = [x0] + [v for s in streets_x for v in (s.lo, s.hi)] + [x1]
    ycuts = [y0] + [v for s in streets_y for v in (s.lo, s.hi)] + [y1]
    out = []
    for a in range(0, len(xcuts), 2):
        for b in range(0, len(ycuts), 2):
            west = streets_x[a // 2 - 1] if a > 0 else None
            east = streets_x[a // 2] if a // 2 < len(streets_x) else None
            south = streets_y[b // 2 - 1] if b > 0 else None
            north = streets_y[b // 2] if b // 2 < len(streets_y) else None
            out.append(((xcuts[a], xcuts[a + 1], ycuts[b], ycuts[b + 1]), (west, east, south, north)))
    return out


def _edges(rect) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The block's four edges as (start, end, inward normal), west, east, south, north; start->end runs ccw."""
    x0, x1, y0, y1 = rect
    return [
        (np.array([x0, y1]), np.array([x0, y0]), np.array([1.0, 0.0])),
        (np.array([x1, y0]), np.array([x1, y1]), np.array([-1.0, 0.0])),
        (np.array([x0, y0]), np.array([x1, y0]), np.array([0.0, 1.0])),
        (np.array([x1, y1]), np.array([x0, y1]), np.array([0.0, -1.0])),
    ]


def _rect_corners(centre, half, yaw) -> np.ndarray:
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64) * half
    return local @ rot_z(yaw)[:2, :2].T + centre


def _overlaps(corners: np.ndarray, others: list[np.ndarray], clearance: float) -> bool:
    """Separating-axis test of convex quads (4, 2), grown by clearance."""
    for other in others:
        separated = False
        for poly in (corners, other):
            for k in range(4):
                e = poly[(k + 1) % 4] - poly[k]
                n = np.array([-e[1], e[0]]) / max(np.linalg.norm(e), 1e-9)
                pa, pb = corners @ n, other @ n
                if pa.max() + clearance < pb.min() or pb.max() + clearance < pa.min():
                    separated = True
                    break
            if separated:
                break
        if not separated:
            return True
    return False


class _Placer:
    """Puts object builders into the scene on the ground, keeping small things apart."""

    def __init__(self, scene_builder: MeshBuilder, ground: Ground, curb: float) -> None:
        self.builder, self.ground, self.curb = scene_builder, ground, curb
        self.spots: list[tuple[float, float, float]] = []
        self.counts: dict[str, int] = {}

    def free(self, xy, radius: float) -> bool:
        return all((xy[0] - x) ** 2 + (xy[1] - y) ** 2 >= (radius + r) ** 2 for x, y, r in self.spots)

    def put(self, kind: str, obj: MeshBuilder, xy, yaw: float, radius: float = 0.0, on_block: bool = True,
            tilt: bool = False, sink: float = 0.0) -> bool:
        if radius > 0 and not self.free(xy, radius):
            return False
        z = float(self.ground.height(xy[0], xy[1])) + (self.curb if on_block else 0.0) - sink
        R = ground_frame(self.ground, xy[0], xy[1], yaw) if tilt else rot_z(yaw)
        self.builder.extend(obj, R, (xy[0], xy[1], z))
        if radius > 0:
            self.spots.append((float(xy[0]), float(xy[1]), radius))
        self.counts[kind] = self.counts.get(kind, 0) + 1
        return True


def _street_buildings(rng, cfg: StreetConfig, rect, sides, placer: _Placer, footprints, ground: Ground) -> None:
    depth_limit = 0.5 * min(rect[1] - rect[0], rect[3] - rect[2])
    for (p0, p1, inward), street in zip(_edges(rect), sides, strict=True):
        if street is None:
            continue
        along = (p1 - p0) / np.linalg.norm(p1 - p0)
        length = float(np.linalg.norm(p1 - p0))
        s = rng.uniform(0.0, 4.0)
        while s < length - 6.0:
            s += rng.uniform(8.0, 25.0) if rng.random() < 0.15 else rng.uniform(0.0, 4.0)
            width = min(rng.uniform(*cfg.building_width), length - s - 1.0)
            if width < 6.0:
                break
            setback = street.sidewalk + rng.uniform(*cfg.setback)
            depth = min(rng.uniform(*cfg.building_depth), depth_limit - setback - 1.0)
            if depth < 5.0:
                break
            centre = p0 + along * (s + width / 2) + inward * (setback + depth / 2)
            yaw = float(np.arctan2(along[1], along[0]))
            corners = _rect_corners(centre, np.array([width / 2, depth / 2]), yaw)
            if not _overlaps(corners, footprints, 0.3):
                _put_building(rng, cfg, placer, footprints, ground, centre, width, depth, yaw, corners)
            s += width


def _put_building(rng, cfg, placer: _Placer, footprints, ground: Ground, centre, width, depth, yaw, corners) -> None:
    h_corners = ground.height(corners[:, 0], corners[:, 1])
    base = float(h_corners.min()) - 0.5
    height = rng.uniform(*cfg.building_height) + float(h_corners.max() - base)
    obj = building(rng, width, depth, height, cfg)
    placer.builder.extend(obj, rot_z(yaw), (centre[0], centre[1], base + placer.curb))
    placer.counts["buildings"] = placer.counts.get("buildings", 0) + 1
    footprints.append(corners)


def _campus_buildings(rng, cfg: StreetConfig, rect, sides, placer: _Placer, footprints, ground: Ground) -> None:
    x0, x1, y0, y1 = rect
    inset = [rng.uniform(*cfg.campus_setback) if s is not None else 3.0 for s in sides]
    lo = np.array([x0 + inset[0], y0 + inset[2]])
    hi = np.array([x1 - inset[1], y1 - inset[3]])
    if np.any(hi - lo < 12.0):
        return
    for _ in range(int(rng.integers(1, 5))):
        half = np.array([rng.uniform(10.0, 28.0), rng.uniform(7.0, 16.0)]) / 1.0
        half = np.minimum(half, (hi - lo) / 2)
        yaw = rng.choice([0.0, np.pi / 2]) + (rng.uniform(-0.45, 0.45) if rng.random() < 0.4 else 0.0)
        centre = rng.uniform(lo + half.min(), hi - half.min())
        corners = _rect_corners(centre, half, yaw)
        if np.all(corners >= [x0 + 2, y0 + 2]) and np.all(corners <= [x1 - 2, y1 - 2]) and not _overlaps(
                corners, footprints, 6.0):
            _put_building(rng, cfg, placer, footprints, ground, centre, 2 * half[0], 2 * half[1], yaw, corners)
            if rng.random() < 0.5:  # a hedge along its front
                front = centre + rot_z(yaw)[:2, :2] @ np.array([-half[0], -half[1] - 1.5])
                placer.put("hedges", bush(rng, 2 * half[0], rng.uniform(0.6, 1.3)), front, yaw)


def _sidewalk_things(rng, cfg: StreetConfig, rect, sides, placer: _Placer, campus: bool, footprints) -> None:
    """Street lights, signs, street trees, bins and bollards along the curbs of a block."""
    seg = cfg.cylinder_segments
    for (p0, p1, inward), street in zip(_edges(rect), sides, strict=True):
        if street is None:
            continue
        along = (p1 - p0) / np.linalg.norm(p1 - p0)
        length = float(np.linalg.norm(p1 - p0))
        yaw_out = float(np.arctan2(-inward[1], -inward[0]))  # towards the street
        s = rng.uniform(3.0, 12.0)
        while s < length - 3.0:  # street lights, signs between them
            xy = p0 + along * s + inward * 0.6
            placer.put("poles", street_light(rng, rng.uniform(1.2, 2.5), seg), xy, yaw_out, 0.5)
            gap = rng.uniform(*cfg.pole_spacing)
            if rng.random() < cfg.sign_probability and s + gap / 2 < length - 3.0:
                xy = p0 + along * (s + gap / 2) + inward * 0.5
                placer.put("signs", sign(rng, seg), xy, yaw_out + np.pi / 2 + rng.normal(0, 0.2), 0.5)
            s += gap
        if rng.random() < (0.8 if campus else 0.5):  # street trees
            s = rng.uniform(2.0, 8.0)
            while s < length - 2.0:
                xy = p0 + along * s + inward * min(1.4, street.sidewalk * 0.45)
                placer.put("trees", tree(rng, cfg, rng.uniform(0.7, 1.1)), xy, rng.uniform(0, 2 * np.pi), 1.0)
                s += rng.uniform(*cfg.tree_spacing)
        for _ in range(int(rng.poisson(length / 40.0))):  # bins, bollards, boxes
            s = rng.uniform(1.0, length - 1.0)
            xy = p0 + along * s + inward * rng.uniform(0.4, street.sidewalk - 0.4)
            small = MeshBuilder()
            if rng.random() < 0.5:
                small.box((0, 0, 0.5), (0.6, 0.6, 1.0), material=METAL)
            else:
                small.cylinder((0, 0, 0), 0.1, 0.9, 6, material=METAL)
            placer.put("street furniture", small, xy, rng.uniform(0, np.pi), 0.4)
        if campus and rng.random() < 0.3:  # a low wall behind the sidewalk
            wall = MeshBuilder()
            h = rng.uniform(0.5, 1.2)
            wall.box_between((0.0, -0.15, -0.2), (length * rng.uniform(0.3, 0.8), 0.15, h), FACADE)
            placer.put("walls", wall, p0 + along * rng.uniform(2.0, 10.0) + inward * (street.sidewalk + 0.5),
                       float(np.arctan2(along[1], along[0])))


def _lawn_trees(rng, cfg: StreetConfig, rect, placer: _Placer, footprints, per_m2: float) -> None:
    x0, x1, y0, y1 = rect
    for _ in range(int(rng.poisson(per_m2 * (x1 - x0) * (y1 - y0)))):
        xy = rng.uniform([x0 + 3, y0 + 3], [x1 - 3, y1 - 3]) if x1 - x0 > 6 and y1 - y0 > 6 else None
        if xy is None:
            return
        if _overlaps(_rect_corners(xy, np.array([1.0, 1.0]), 0.0), footprints, 1.0):
            continue
        if rng.random() < 0.2:
            placer.put("hedges", bush(rng, rng.uniform(2.0, 8.0), rng.uniform(0.6, 1.5)), xy, rng.uniform(0, np.pi), 2.0)
        else:
            placer.put("trees", tree(rng, cfg, rng.uniform(0.8, 1.3)), xy, rng.uniform(0, 2 * np.pi), 2.5)


def _parked_cars(rng, cfg: StreetConfig, streets: tuple[list[Street], list[Street]], extent, placer: _Placer) -> None:
    seg = cfg.cylinder_segments
    for axis in (0, 1):
        cross = streets[1 - axis]
        span = (extent[2], extent[3]) if axis == 0 else (extent[0], extent[1])
        for street in streets[axis]:
            for side, parked in zip((-1, 1), street.parking, strict=True):
                if not parked:
                    continue
                offset = street.c + side * (street.width / 2 - cfg.parking_width / 2)
                s = span[0] + rng.uniform(2.0, 10.0)
                while s < span[1] - 5.0:
                    obj, length, width = car(rng, seg)
                    mid = s + length / 2
                    if all(abs(mid - c.c) > c.width / 2 + 8.0 + length / 2 for c in cross):
                        lateral = offset + rng.normal(0.0, 0.12)
                        xy = np.array([lateral, mid]) if axis == 0 else np.array([mid, lateral])
                        yaw = (np.pi / 2 if axis == 0 else 0.0) + rng.choice([0.0, np.pi]) + rng.normal(0.0, 0.03)
                        placer.put("cars", obj, xy, float(yaw), on_block=False, tilt=True)
                    s += length + rng.uniform(*cfg.car_gap)


def build_street_scene(rng: np.random.Generator, cfg: StreetConfig, name: str = "street") -> StreetScene:
    """A town drawn from rng: streets, ground, blocks and everything on them, meshed."""
    campus = rng.random() < cfg.campus_probability
    streets_x, x1 = _streets(rng, cfg, campus, 0)
    streets_y, y1 = _streets(rng, cfg, campus, 1)
    extent = (0.0, x1, 0.0, y1)
    slope = rng.uniform(-cfg.grade, cfg.grade, 2) / np.sqrt(2.0)
    k = int(rng.integers(cfg.bumps[0], cfg.bumps[1] + 1))
    bumps = np.stack([rng.uniform(0, x1, k), rng.uniform(0, y1, k),
                      rng.uniform(*cfg.bump_height, k) * rng.choice([-1.0, 1.0], k), rng.uniform(*cfg.bump_radius, k)],
                     axis=1)
    ground = Ground((float(slope[0]), float(slope[1])), bumps)
    builder = MeshBuilder()
    _height_grid(builder, extent, cfg.ground_cell, ground.height, lambda x, y: np.full(len(x), ROAD))
    placer = _Placer(builder, ground, cfg.curb_height)
    footprints: list[np.ndarray] = []
    blocks = _blocks(streets_x, streets_y, extent)
    for rect, sides in blocks:
        sidewalks = [(s.sidewalk if s is not None else 0.0) for s in sides]

        def plate_material(x, y, rect=rect, sw=sidewalks):
            if not campus:
                return np.full(len(x), SIDEWALK)
            near = (x < rect[0] + sw[0]) | (x > rect[1] - sw[1]) | (y < rect[2] + sw[2]) | (y > rect[3] - sw[3])
            return np.where(near, SIDEWALK, GRASS)

        _height_grid(builder, rect, cfg.ground_cell, lambda x, y: ground.height(x, y) + cfg.curb_height,
                     plate_material)
        for (p0, p1, _), street in zip(_edges(rect), sides, strict=True):
            if street is not None:
                _curb(builder, p0, p1, ground, cfg.curb_height, cfg.ground_cell)
    for rect, sides in blocks:
        if campus:
            _campus_buildings(rng, cfg, rect, sides, placer, footprints, ground)
        else:
            _street_buildings(rng, cfg, rect, sides, placer, footprints, ground)
    for rect, sides in blocks:
        _sidewalk_things(rng, cfg, rect, sides, placer, campus, footprints)
        if campus:
            _lawn_trees(rng, cfg, rect, placer, footprints, 1.0 / 350.0)
    _parked_cars(rng, cfg, (streets_x, streets_y), extent, placer)
    counts = dict(placer.counts)
    return StreetScene(name, "campus" if campus else "street", builder.build(), ground, (streets_x, streets_y),
                       extent, cfg.lane_width, footprints, counts)

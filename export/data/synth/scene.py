"""Procedural indoor scenes: floor plans with rooms, walls with doors and windows, furniture, clutter.

A floor plan is a small grid of rectangular cells (cut coordinates `xs`, `ys`)
labelled with a room id, -1 outside: one room, an L-shaped room (a corner cell
left out), two or three rooms. Walls run along cell edges whose two sides
differ; they are built from boxes around their openings (doors and wide
passages in interior walls, windows and sometimes an entrance door in
exterior walls; windows are holes, the sensor sees nothing through them, as a
Kinect through glass). Each room gets a type (living room, bedroom, office,
kitchen, storage, dining room) and furniture placed against walls, in corners
and in groups (table and chairs, desk and chair, bed and nightstands, sofa
and coffee table), then small objects on tables, shelves and counters, and
items on the walls. A 5 cm occupancy grid keeps pieces apart, door swings
and windows clear, and gives the free floor the camera walks on.

Coordinates: metres, z up, the floor at z = 0; x, y span the plan from (0, 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from . import furniture as F
from .config import MATTE, SHINY, SceneConfig
from .mesh import MeshBuilder, TriMesh, rot_z

GRID = 0.05  # occupancy grid resolution
ROOM_TYPES = ("living", "bedroom", "office", "kitchen", "storage", "dining")


@dataclass
class Opening:
    start: float  # along the running axis of the wall (absolute coordinate)
    end: float
    bottom: float
    top: float
    kind: str  # "door", "passage", "window", "entrance"


@dataclass
class WallSegment:
    """A straight wall: the line x = c (axis 0, running along y) or y = c (axis 1, running along x)."""

    axis: int
    c: float
    s0: float
    s1: float
    rooms: tuple[int, int]  # room on the low side, room on the high side (-1: outside)
    thickness: float
    openings: list[Opening] = field(default_factory=list)

    @property
    def exterior(self) -> bool:
        return -1 in self.rooms

    @property
    def length(self) -> float:
        return self.s1 - self.s0


@dataclass
class WallFace:
    """One side of a wall as seen from a room: the plane `coord` along `segment.axis`, normal into the room."""

    room: int
    segment: WallSegment
    side: int  # -1: the low side of the wall, +1: the high side
    s0: float
    s1: float

    @property
    def coord(self) -> float:
        return self.segment.c + self.side * self.segment.thickness / 2

    @property
    def normal(self) -> np.ndarray:
        n = np.zeros(2)
        n[self.segment.axis] = self.side
        return n

    @property
    def length(self) -> float:
        return self.s1 - self.s0

    def point(self, s: float, offset: float) -> np.ndarray:
        """(x, y) at s along the face, offset metres into the room."""
        p = np.zeros(2)
        p[self.segment.axis] = self.coord + self.side * offset
        p[1 - self.segment.axis] = s
        return p

    def yaw_facing_room(self) -> float:
        """Yaw that turns an item's +y (its front) to the face normal."""
        n = self.normal
        return float(np.arctan2(-n[0], n[1]))


@dataclass
class Placed:
    name: str
    x: float
    y: float
    yaw: float
    item: F.Item
    room: int
    oid: int = 0


@dataclass
class Scene:
    """A scene mesh with what the camera walk needs."""

    scene_id: str
    mesh: TriMesh
    height: float
    rooms: list[str]
    plan_xs: np.ndarray
    plan_ys: np.ndarray
    plan_labels: np.ndarray
    grid_origin: np.ndarray  # (2,) x, y of cell (0, 0)'s corner
    walkable: np.ndarray  # (GX, GY) bool, free floor at the default 0.4 m clearance
    walk_clearance: np.ndarray  # (GX, GY) float: metres to walls / tall furniture (low furniture counts 0.15 m less)
    interest_points: np.ndarray  # (P, 3) look-at targets
    interest_weights: np.ndarray  # (P,) how much an operator wants to look at each
    objects: list[str]
    segments: list[WallSegment] = field(default_factory=list)

    def to_grid(self, xy: np.ndarray) -> np.ndarray:
        return np.floor((np.asarray(xy)[..., :2] - self.grid_origin) / GRID).astype(np.int64)

    def grid_to_xy(self, ij: np.ndarray) -> np.ndarray:
        return (np.asarray(ij) + 0.5) * GRID + self.grid_origin

    def free_floor(self, clearance: float) -> np.ndarray:
        """(GX, GY) bool: where an operator can stand with this clearance (m) to obstacles."""
        return self.walk_clearance >= clearance - 1e-9

    def is_walkable(self, xy: np.ndarray, free: np.ndarray | None = None) -> np.ndarray:
        """(...) bool for points xy (..., 2): on the free floor (`free`, default self.walkable)."""
        free = self.walkable if free is None else free
        ij = self.to_grid(xy)
        inside = (ij[..., 0] >= 0) & (ij[..., 1] >= 0) & (ij[..., 0] < self.walkable.shape[0]) & (
            ij[..., 1] < self.walkable.shape[1])
        ok = np.zeros(ij.shape[:-1], dtype=bool)
        ok[inside] = free[ij[inside][:, 0], ij[inside][:, 1]]
        return ok


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


# ----------------------------------------------------------------- floor plan


def _floor_plan(rng: np.random.Generator, cfg: SceneConfig):
    lo, hi = cfg.room_size
    weights = np.asarray(cfg.layout_weights, dtype=np.float64)
    layout = int(rng.choice(4, p=weights / weights.sum()))
    if layout == 0:
        W, D = _u(rng, lo, min(hi, 6.5)), _u(rng, lo, min(hi, 5.5))
        xs, ys, labels = [0, W], [0, D], np.array([[0]])
    elif layout == 1:
        W, D = _u(rng, max(lo, 4.2), hi), _u(rng, max(lo, 3.8), hi - 1.0)
        xs, ys = [0, W * _u(rng, 0.4, 0.65), W], [0, D * _u(rng, 0.4, 0.65), D]
        labels = np.zeros((2, 2), dtype=np.int64)
        labels[int(rng.integers(2)), int(rng.integers(2))] = -1
    elif layout == 2:
        W, D = _u(rng, max(lo, 5.5), hi), _u(rng, lo, min(hi, 5.5))
        xs, ys, labels = [0, W * _u(rng, 0.35, 0.65), W], [0, D], np.array([[0], [1]])
    else:
        W, D = _u(rng, max(lo, 6.0), hi), _u(rng, max(lo, 5.0), hi)
        xs, ys = [0, W * _u(rng, 0.4, 0.6), W], [0, D * _u(rng, 0.4, 0.6), D]
        labels = [np.array([[0, 1], [2, 2]]), np.array([[0, 0], [1, 2]]), np.array([[0, 1], [0, 2]])][
            int(rng.integers(3))]
        if rng.random() < 0.3:  # one of the three as an L missing: leave a corner outside
            labels = labels.copy()
            labels[1, 1] = -1
            labels[labels == labels.max()] = labels.max()
            labels = _relabel(labels)
    xs, ys = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
    if rng.random() < 0.5:  # transpose the plan
        xs, ys, labels = ys, xs, labels.T
    return xs, ys, np.ascontiguousarray(labels)


def _relabel(labels: np.ndarray) -> np.ndarray:
    out = labels.copy()
    ids = [v for v in np.unique(labels) if v >= 0]
    for new, old in enumerate(ids):
        out[labels == old] = new
    return out


def _wall_segments(xs, ys, labels, t_ext: float, t_int: float) -> list[WallSegment]:
    nx, ny = labels.shape

    def lab(i, j):
        return int(labels[i, j]) if 0 <= i < nx and 0 <= j < ny else -1

    segments: list[WallSegment] = []
    for axis in (0, 1):
        n_lines = (nx if axis == 0 else ny) + 1
        n_run = ny if axis == 0 else nx
        cuts_c = xs if axis == 0 else ys
        cuts_s = ys if axis == 0 else xs
        for k in range(n_lines):
            current = None
            for r in range(n_run):
                pair = (lab(k - 1, r), lab(k, r)) if axis == 0 else (lab(r, k - 1), lab(r, k))
                if pair[0] == pair[1]:
                    pair = None
                if current is not None and pair == current.rooms:
                    current.s1 = float(cuts_s[r + 1])
                    continue
                if current is not None:
                    segments.append(current)
                    current = None
                if pair is not None:
                    t = t_ext if -1 in pair else t_int
                    current = WallSegment(axis, float(cuts_c[k]), float(cuts_s[r]), float(cuts_s[r + 1]), pair, t)
            if current is not None:
                segments.append(current)
    return segments


def _place_openings(rng, seg: WallSegment, height: float, want_entrance: bool) -> None:
    margin = seg.thickness / 2 + 0.15
    lo, hi = seg.s0 + margin, seg.s1 - margin

    def try_add(width, bottom, top, kind, tries=20):
        for _ in range(tries):
            if hi - lo < width:
                return False
            a = _u(rng, lo, hi - width)
            b = a + width
            if all(b + 0.3 < o.start or a - 0.3 > o.end for o in seg.openings):
                seg.openings.append(Opening(a, b, bottom, top, kind))
                return True
        return False

    if not seg.exterior:
        if rng.random() < 0.3 and seg.length > 2.2:
            w = _u(rng, 1.2, min(2.4, seg.length - 2 * margin))
            try_add(w, 0.0, _u(rng, 2.05, min(2.4, height - 0.1)), "passage")
        else:
            try_add(_u(rng, 0.78, 0.95), 0.0, _u(rng, 2.0, min(2.15, height - 0.15)), "door")
    else:
        if want_entrance:
            try_add(_u(rng, 0.85, 1.0), 0.0, _u(rng, 2.0, min(2.2, height - 0.1)), "entrance")
        n_win = int(rng.integers(0, int(np.ceil(seg.length / 3.0)) + 1)) if rng.random() < 0.7 else 0
        for _ in range(n_win):
            sill = _u(rng, 0.6, 1.1)
            top = min(height - 0.12, sill + _u(rng, 0.8, 1.5))
            try_add(_u(rng, 0.5, min(1.6, max(0.55, seg.length / 3))), sill, top, "window")
    seg.openings.sort(key=lambda o: o.start)


def _box_along(m: MeshBuilder, seg: WallSegment, a: float, b: float, z0: float, z1: float,
               c0: float, c1: float, material: int = MATTE) -> None:
    """Box spanning [a, b] along the wall, [c0, c1] across it (absolute), [z0, z1] in height."""
    if b - a <= 1e-4 or z1 - z0 <= 1e-4 or c1 - c0 <= 1e-4:
        return
    if seg.axis == 0:
        m.box_between((c0, a, z0), (c1, b, z1), material)
    else:
        m.box_between((a, c0, z0), (b, c1, z1), material)


def _build_wall(m: MeshBuilder, rng, seg: WallSegment, height: float) -> None:
    h = seg.thickness / 2
    c0, c1 = seg.c - h, seg.c + h
    a0, a1 = seg.s0 - h, seg.s1 + h  # overlap the corners
    cursor = a0
    for o in seg.openings:
        _box_along(m, seg, cursor, o.start, 0.0, height, c0, c1)
        _box_along(m, seg, o.start, o.end, 0.0, o.bottom, c0, c1)
        _box_along(m, seg, o.start, o.end, o.top, height, c0, c1)
        cursor = o.end
    _box_along(m, seg, cursor, a1, 0.0, height, c0, c1)
    for o in seg.openings:
        _furnish_opening(m, rng, seg, o)


def _furnish_opening(m: MeshBuilder, rng, seg: WallSegment, o: Opening) -> None:
    """Casings, sills, frames and door leaves of one opening."""
    h = seg.thickness / 2
    sides = [s for s, room in zip((-1, 1), seg.rooms, strict=True) if room >= 0]
    trim = _u(rng, 0.05, 0.09)
    proud = _u(rng, 0.01, 0.025)
    if o.kind in ("door", "passage", "entrance"):
        for side in sides:  # casing around the opening on each room side
            face = seg.c + side * h
            c0, c1 = sorted((face, face + side * proud))
            _box_along(m, seg, o.start - trim, o.start, 0.0, o.top + trim, c0, c1)
            _box_along(m, seg, o.end, o.end + trim, 0.0, o.top + trim, c0, c1)
            _box_along(m, seg, o.start - trim, o.end + trim, o.top, o.top + trim, c0, c1)
        if o.kind == "passage":
            return
        closed = rng.random() < (0.5 if o.kind == "entrance" else 0.15)
        angle = 0.0 if closed else _u(rng, 0.25, 1.8)
        side = sides[int(rng.integers(len(sides)))]
        dirx = 1.0 if rng.random() < 0.5 else -1.0  # hinge at the start (+1) or the end (-1) of the opening
        width = o.end - o.start - 0.01
        thick = 0.04
        along = np.zeros(2)
        along[1 - seg.axis] = 1.0
        across = np.zeros(2)
        across[seg.axis] = side
        e = dirx * along
        leaf_dir = np.cos(angle) * e + np.sin(angle) * across  # from the hinge to the free edge
        thick_dir = np.sin(angle) * e - np.cos(angle) * across  # closed: into the wall
        q = np.array([-leaf_dir[1], leaf_dir[0]])
        sign = 1.0 if float(q @ thick_dir) > 0 else -1.0
        leaf = MeshBuilder()
        leaf.box((width / 2, sign * thick / 2, (o.top - 0.01) / 2), (width, thick, o.top - 0.015))
        for y in (sign * (thick + 0.015), -sign * 0.015):
            leaf.box((width - 0.07, y, 1.0), (0.12, 0.02, 0.02), material=SHINY)
        R = np.array([[leaf_dir[0], q[0], 0.0], [leaf_dir[1], q[1], 0.0], [0.0, 0.0, 1.0]])
        hinge_s = o.start + 0.005 if dirx > 0 else o.end - 0.005
        face = seg.c + side * (h - 0.005)
        origin = (face, hinge_s, 0.0) if seg.axis == 0 else (hinge_s, face, 0.0)
        m.extend(leaf, R, origin)
        return
    # window: sill board, frame inside the reveal, sometimes a mullion
    depth = _u(rng, 0.02, 0.06)
    for side in sides:
        face = seg.c + side * h
        c0, c1 = sorted((face - side * 0.02, face + side * depth))
        _box_along(m, seg, o.start - 0.05, o.end + 0.05, o.bottom - 0.025, o.bottom, c0, c1)
    fw = _u(rng, 0.04, 0.07)
    c0, c1 = seg.c - 0.03, seg.c + 0.03
    _box_along(m, seg, o.start, o.start + fw, o.bottom, o.top, c0, c1)
    _box_along(m, seg, o.end - fw, o.end, o.bottom, o.top, c0, c1)
    _box_along(m, seg, o.start, o.end, o.bottom, o.bottom + fw, c0, c1)
    _box_along(m, seg, o.start, o.end, o.top - fw, o.top, c0, c1)
    if rng.random() < 0.6 and o.end - o.start > 0.9:
        mid = (o.start + o.end) / 2
        _box_along(m, seg, mid - fw / 2, mid + fw / 2, o.bottom, o.top, c0, c1)
    if rng.random() < 0.3:
        z = o.bottom + (o.top - o.bottom) * _u(rng, 0.55, 0.75)
        _box_along(m, seg, o.start, o.end, z - fw / 2, z + fw / 2, c0, c1)


# ----------------------------------------------------------------- occupancy grid


class _Grid:
    def __init__(self, xs, ys, labels):
        self.origin = np.array([xs[0] - 0.5, ys[0] - 0.5])
        self.shape = (int(np.ceil((xs[-1] - xs[0] + 1.0) / GRID)), int(np.ceil((ys[-1] - ys[0] + 1.0) / GRID)))
        cx = self.origin[0] + (np.arange(self.shape[0]) + 0.5) * GRID
        cy = self.origin[1] + (np.arange(self.shape[1]) + 0.5) * GRID
        ix = np.searchsorted(xs, cx) - 1
        iy = np.searchsorted(ys, cy) - 1
        room = np.full(self.shape, -1, dtype=np.int64)
        okx = (ix >= 0) & (ix < len(xs) - 1)
        oky = (iy >= 0) & (iy < len(ys) - 1)
        sub = labels[np.clip(ix, 0, len(xs) - 2)][:, np.clip(iy, 0, len(ys) - 2)]
        room[np.ix_(okx, oky)] = sub[np.ix_(okx, oky)]
        self.room = room
        self.blocked = np.zeros(self.shape, dtype=bool)  # walls
        self.keep_clear = np.zeros(self.shape, dtype=bool)  # door swings
        self.sill = np.full(self.shape, np.inf)  # lowest window sill in front of a window
        self.owner = np.zeros(self.shape, dtype=np.int64)  # 0: free, else object id
        self.top = np.zeros(self.shape)  # height of the object on the cell

    def rect_cells(self, cx, cy, w, d, yaw) -> tuple[np.ndarray, np.ndarray] | None:
        c, s = np.cos(yaw), np.sin(yaw)
        ex = abs(c) * w / 2 + abs(s) * d / 2
        ey = abs(s) * w / 2 + abs(c) * d / 2
        i0, i1 = int(np.floor((cx - ex - self.origin[0]) / GRID)), int(np.ceil((cx + ex - self.origin[0]) / GRID))
        j0, j1 = int(np.floor((cy - ey - self.origin[1]) / GRID)), int(np.ceil((cy + ey - self.origin[1]) / GRID))
        if i0 < 0 or j0 < 0 or i1 > self.shape[0] or j1 > self.shape[1]:
            return None
        ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
        px = self.origin[0] + (ii + 0.5) * GRID - cx
        py = self.origin[1] + (jj + 0.5) * GRID - cy
        lx, ly = c * px + s * py, -s * px + c * py
        inside = (np.abs(lx) <= w / 2) & (np.abs(ly) <= d / 2)
        if not inside.any():
            inside[(ii - i0) == (i1 - i0) // 2] = True
        return ii[inside], jj[inside]

    def mark_rect(self, layer: np.ndarray, value, cx, cy, w, d, yaw) -> None:
        cells = self.rect_cells(cx, cy, w, d, yaw)
        if cells is not None:
            if layer.dtype == bool:
                layer[cells] = value
            else:
                layer[cells] = np.minimum(layer[cells], value)

    def fits(self, room, cx, cy, w, d, yaw, height, margin=0.03, ignore=()) -> bool:
        cells = self.rect_cells(cx, cy, w + 2 * margin, d + 2 * margin, yaw)
        if cells is None:
            return False
        owner = self.owner[cells]
        free_owner = (owner == 0) | np.isin(owner, list(ignore)) if ignore else owner == 0
        return bool(np.all((self.room[cells] == room) & ~self.blocked[cells] & ~self.keep_clear[cells]
                           & free_owner & (self.sill[cells] > height)))


# ----------------------------------------------------------------- furnishing


class _Furnisher:
    def __init__(self, rng, grid: _Grid, faces: list[WallFace], mesh: MeshBuilder, height: float,
                 cfg: SceneConfig):
        self.rng, self.grid, self.faces, self.mesh, self.height, self.cfg = rng, grid, faces, mesh, height, cfg
        self.placed: list[Placed] = []
        self.interest: list[np.ndarray] = []
        self.interest_weight: list[float] = []
        self._next_id = 1

    # -- placing

    def commit(self, item: F.Item, room: int, x: float, y: float, yaw: float, clutter=True,
               prefer: tuple[str, ...] = ()) -> Placed:
        R = rot_z(yaw)
        self.mesh.extend(item.mesh, R, (x, y, 0.0))
        oid = self._next_id
        self._next_id += 1
        cells = self.grid.rect_cells(x, y, item.width, item.depth, yaw)
        if cells is not None:
            self.grid.owner[cells] = oid
            self.grid.top[cells] = np.maximum(self.grid.top[cells], item.height)
        placed = Placed(item.name, x, y, yaw, item, room, oid)
        self.placed.append(placed)
        self._look(np.array([x, y, item.height * 0.6]), 2.0 + item.height)
        if clutter:
            for surface in item.surfaces:
                self._clutter(surface, R, np.array([x, y, 0.0]), prefer)
        return placed

    def _clutter(self, surface: F.Surface, R, t, prefer) -> None:
        rng = self.rng
        area = surface.w * surface.d
        n = min(12, int(rng.poisson(area * 7.0 * self.cfg.clutter_density)))
        taken: list[tuple[float, float, float]] = []
        for _ in range(n):
            mesh, w, d, h = F.clutter_object(rng, prefer)
            if h > surface.clearance or w > surface.w or d > surface.d:
                continue
            for _try in range(6):
                lx = _u(rng, surface.cx - (surface.w - w) / 2, surface.cx + (surface.w - w) / 2)
                ly = _u(rng, surface.cy - (surface.d - d) / 2, surface.cy + (surface.d - d) / 2)
                r = 0.5 * max(w, d)
                if all((lx - a) ** 2 + (ly - b) ** 2 > (r + c) ** 2 for a, b, c in taken):
                    taken.append((lx, ly, r))
                    yaw = _u(rng, -np.pi, np.pi)
                    self.mesh.extend(mesh, R @ rot_z(yaw), R @ np.array([lx, ly, surface.z]) + t)
                    break
        if taken:
            c = R @ np.array([surface.cx, surface.cy, surface.z + 0.1]) + t
            self._look(c, 1.0 + len(taken))

    def _look(self, point: np.ndarray, weight: float) -> None:
        self.interest.append(point)
        self.interest_weight.append(weight)

    def faces_of(self, room: int, min_length: float = 0.0) -> list[WallFace]:
        return [f for f in self.faces if f.room == room and f.length >= min_length]

    def against_wall(self, item: F.Item, room: int, face: WallFace | None = None, tries: int = 30,
                     corner: bool = False, check_height: float | None = None, **commit) -> Placed | None:
        rng = self.rng
        faces = [face] if face is not None else self.faces_of(room, item.width + 0.1)
        if not faces:
            return None
        lengths = np.array([f.length for f in faces])
        for _ in range(tries):
            f = faces[int(rng.choice(len(faces), p=lengths / lengths.sum()))]
            lo, hi = f.s0 + item.width / 2 + 0.02, f.s1 - item.width / 2 - 0.02
            if hi < lo:
                continue
            if corner:
                s = lo + _u(rng, 0, 0.25) if rng.random() < 0.5 else hi - _u(rng, 0, 0.25)
                s = min(max(s, lo), hi)
            else:
                s = _u(rng, lo, hi)
            placed = self._at_wall(item, room, f, s, check_height, **commit)
            if placed is not None:
                return placed
        return None

    def find_spot(self, room: int, w: float, d: float, height: float, tries: int = 40,
                  random_yaw: bool = False, margin: float = 0.05) -> tuple[float, float, float] | None:
        """A free pose (x, y, yaw) for a w x d footprint anywhere in the room."""
        rng = self.rng
        cells = np.argwhere(self.grid.room == room)
        if len(cells) == 0:
            return None
        for _ in range(tries):
            i, j = cells[int(rng.integers(len(cells)))]
            x, y = self.grid.origin + (np.array([i, j]) + 0.5) * GRID
            yaw = _u(rng, -np.pi, np.pi) if random_yaw else (
                int(rng.integers(4)) * np.pi / 2 + np.deg2rad(_u(rng, -8, 8)))
            if self.grid.fits(room, x, y, w, d, yaw, height, margin=margin):
                return float(x), float(y), float(yaw)
        return None

    def free_spot(self, item: F.Item, room: int, tries: int = 40, random_yaw: bool = False,
                  margin: float = 0.05, **commit) -> Placed | None:
        spot = self.find_spot(room, item.width, item.depth, item.height, tries, random_yaw, margin)
        return None if spot is None else self.commit(item, room, *spot, **commit)

    def relative(self, item: F.Item, room: int, anchor: Placed, dx: float, dy: float, dyaw: float,
                 ignore=(), **commit) -> Placed | None:
        R = rot_z(anchor.yaw)
        x, y = np.array([anchor.x, anchor.y]) + R[:2, :2] @ np.array([dx, dy])
        yaw = anchor.yaw + dyaw
        if self.grid.fits(room, x, y, item.width, item.depth, yaw, item.height, margin=0.0, ignore=ignore):
            return self.commit(item, room, float(x), float(y), yaw, **commit)
        return None

    # -- groups

    def chairs_around(self, table: Placed, room: int, p_missing: float = 0.15) -> None:
        rng = self.rng
        t = table.item
        spots = []
        if t.name == "round_table":
            n = int(rng.integers(2, 6))
            a0 = _u(rng, 0, 2 * np.pi)
            for k in range(n):
                a = a0 + 2 * np.pi * k / n
                spots.append((a, t.width / 2))
        else:
            for side in (1, -1):
                n = max(1, int(t.width / 0.62))
                for k in range(n):
                    spots.append(((-t.width / 2 + t.width * (k + 0.5) / n), side, "long"))
            if t.depth > 0.7 and rng.random() < 0.5:
                for side in (1, -1):
                    spots.append((side, 0.0, "short"))
        for spot in spots:
            if rng.random() < p_missing:
                continue
            c = F.chair(rng)
            pull = _u(rng, -0.05, 0.35)
            jitter = np.deg2rad(_u(rng, -25, 25))
            if t.name == "round_table":
                a, r = spot
                dist = r + c.depth / 2 + pull - 0.05
                dx, dy = dist * np.cos(a), dist * np.sin(a)
                dyaw = a + np.pi / 2 + jitter  # chair front (+y) towards the centre
            elif spot[2] == "long":
                x, side, _ = spot
                dx, dy = x + _u(rng, -0.05, 0.05), side * (t.depth / 2 + c.depth / 2 + pull - 0.08)
                dyaw = (np.pi if side > 0 else 0.0) + jitter
            else:
                side = spot[0]
                dx, dy = side * (t.width / 2 + c.depth / 2 + pull - 0.08), 0.0
                dyaw = (np.pi / 2 if side > 0 else -np.pi / 2) + jitter
            self.relative(c, room, table, dx, dy, dyaw, ignore=(table.oid,), clutter=False)

    def dining_group(self, room: int) -> None:
        t = F.table(self.rng)
        for extra in (1.0, 0.7, 0.4):  # room for the chairs
            spot = self.find_spot(room, t.width + extra, t.depth + extra, t.height, tries=30)
            if spot is not None:
                break
        else:
            return
        table = self.commit(t, room, *spot)
        self.chairs_around(table, room)
        if self.rng.random() < 0.6:
            self.ceiling_lamp_at(table.x, table.y)

    def ceiling_lamp_at(self, x: float, y: float) -> None:
        self.mesh.extend(F.ceiling_lamp(self.rng, self.height), None, (x, y, 0.0))

    def wall_items(self, room: int, n: int) -> None:
        rng = self.rng
        faces = self.faces_of(room, 0.8)
        for _ in range(n):
            if not faces:
                return
            f = faces[int(rng.integers(len(faces)))]
            windows = [o for o in f.segment.openings if o.kind == "window"]
            item = F.wall_item(rng, min([o.bottom for o in windows], default=1.0))
            if item.name == "radiator":
                if not windows:
                    continue
                o = windows[int(rng.integers(len(windows)))]
                s = (o.start + o.end) / 2
            else:
                lo, hi = f.s0 + item.width / 2 + 0.05, f.s1 - item.width / 2 - 0.05
                if hi < lo:
                    continue
                s = _u(rng, lo, hi)
                z0 = item.height - 1.0  # rough bottom of the item
                if any(o.start - 0.05 < s + item.width / 2 and o.end + 0.05 > s - item.width / 2
                       and (o.kind != "window" or o.top + 0.05 > z0) for o in f.segment.openings):
                    continue
            x, y = f.point(s, item.depth / 2 + 0.001)
            yaw = f.yaw_facing_room()
            cells = self.grid.rect_cells(x, y, item.width, 0.2, yaw)
            if cells is None:
                continue
            if item.name != "radiator" and np.any(self.grid.top[cells] > item.height - 0.9):
                continue
            self.mesh.extend(item.mesh, rot_z(yaw), (x, y, 0.0))
            self._look(np.array([x, y, item.height - 0.2]), 1.0)

    # -- rooms

    def furnish(self, room: int, kind: str) -> None:
        rng = self.rng
        dens = self.cfg.furniture_density

        def count(lo, hi):
            return int(rng.integers(lo, hi + 1) * dens + rng.random() * 0.5)

        wall = self.against_wall
        if kind == "living":
            sofa = wall(F.sofa(rng), room, clutter=False)
            if sofa is not None and rng.random() < 0.85:
                ct = F.coffee_table(rng)
                self.relative(ct, room, sofa, 0.0, sofa.item.depth / 2 + _u(rng, 0.3, 0.5) + ct.depth / 2, 0.0)
            if sofa is not None and rng.random() < 0.7:
                opposite = [f for f in self.faces_of(room, 1.2) if
                            np.dot(f.normal, [-np.sin(sofa.yaw), np.cos(sofa.yaw)]) < -0.9]
                tv = F.tv_stand(rng)
                if opposite:
                    wall(tv, room, face=opposite[int(rng.integers(len(opposite)))])
                else:
                    wall(tv, room)
            for _ in range(count(0, 2)):
                self.free_spot(F.sofa(rng, seats=1), room, random_yaw=True, clutter=False)
            for _ in range(count(0, 2)):
                wall(F.bookshelf(rng), room)
            for _ in range(count(0, 1)):
                wall(F.cabinet(rng), room)
            for _ in range(count(0, 2)):
                wall(F.floor_lamp(rng), room, corner=True)
            if rng.random() < 0.3:
                self.dining_group(room)
        elif kind == "bedroom":
            b = wall(F.bed(rng), room, clutter=False)
            if b is not None:
                for side in (-1, 1):
                    if rng.random() < 0.7:
                        ns = F.nightstand(rng)
                        self.relative(ns, room, b, side * (b.item.width / 2 + ns.width / 2 + 0.03),
                                      -b.item.depth / 2 + ns.depth / 2, 0.0, prefer=("lamp", "books", "cup"))
            for _ in range(count(0, 1)):
                wall(F.wardrobe(rng), room)
            if rng.random() < 0.5:
                self._desk_with_chair(room)
            for _ in range(count(0, 1)):
                wall(F.bookshelf(rng), room)
            for _ in range(count(0, 1)):
                wall(F.cabinet(rng), room)
            if rng.random() < 0.3:
                self.free_spot(F.sofa(rng, seats=1), room, random_yaw=True, clutter=False)
        elif kind == "office":
            for _ in range(max(1, count(1, 4))):
                self._desk_with_chair(room)
            for _ in range(count(0, 3)):
                wall(F.cabinet(rng), room)
            for _ in range(count(0, 2)):
                wall(F.bookshelf(rng), room)
            if rng.random() < 0.3:
                self.dining_group(room)
        elif kind == "kitchen":
            self._counters(room)
            wall(F.fridge(rng), room)
            if rng.random() < 0.75:
                self.dining_group(room)
            for _ in range(count(0, 1)):
                wall(F.cabinet(rng), room)
        elif kind == "storage":
            for _ in range(count(2, 5)):
                wall(F.bookshelf(rng), room)
            for _ in range(count(0, 2)):
                wall(F.cabinet(rng), room)
            for _ in range(count(2, 6)):
                if rng.random() < 0.5:
                    wall(F.box_stack(rng), room, corner=rng.random() < 0.5)
                else:
                    self.free_spot(F.box_stack(rng), room, random_yaw=True)
            if rng.random() < 0.5:
                wall(F.table(rng, "rect"), room)
        else:  # dining
            self.dining_group(room)
            for _ in range(count(1, 2)):
                wall(F.cabinet(rng), room)
            for _ in range(count(0, 1)):
                wall(F.bookshelf(rng), room)
        # everywhere: curtains, storage along the free walls, plants, boxes, floor clutter, wall items
        self._curtains(room)
        self._fill_walls(room, kind)
        for _ in range(count(0, 3)):
            wall(F.plant(rng), room, corner=True)
        for _ in range(count(0, 2)):
            if rng.random() < 0.5:
                wall(F.box_stack(rng), room, corner=True)
            else:
                self.free_spot(F.box_stack(rng), room, random_yaw=True)
        if rng.random() < 0.4:
            self.free_spot(F.floor_lamp(rng), room)
        area = float((self.grid.room == room).sum()) * GRID * GRID
        for _ in range(int(rng.poisson(area * 0.25 * dens))):
            self.free_spot(F.floor_clutter(rng), room, tries=10, random_yaw=True, margin=0.02)
        self.wall_items(room, count(3, 9))
        if rng.random() < 0.6:
            cells = np.argwhere(self.grid.room == room)
            i, j = cells[int(rng.integers(len(cells)))]
            x, y = self.grid.origin + (np.array([i, j]) + 0.5) * GRID
            self.ceiling_lamp_at(x, y)

    STORAGE = {
        "living": {"bookshelf": 3, "cabinet": 3, "plant": 2, "floor_lamp": 1, "box_stack": 1, "armchair": 1},
        "bedroom": {"cabinet": 3, "bookshelf": 2, "wardrobe": 1.5, "plant": 1, "box_stack": 1, "desk": 1},
        "office": {"cabinet": 3, "bookshelf": 3, "box_stack": 2, "plant": 1, "desk": 2, "chair": 1},
        "kitchen": {"cabinet": 2, "counter": 2, "box_stack": 1, "plant": 0.5, "bookshelf": 1},
        "storage": {"bookshelf": 4, "box_stack": 3, "cabinet": 2},
        "dining": {"cabinet": 3, "bookshelf": 2, "plant": 2, "box_stack": 1, "chair": 1},
    }

    def _fill_walls(self, room: int, kind: str) -> None:
        """Storage packed along the walls, left to right, with random gaps (a random share stays bare)."""
        rng = self.rng
        table = self.STORAGE[kind]
        names = list(table)
        weights = np.array([table[n] for n in names], dtype=np.float64)
        fill = _u(rng, 0.5, 0.95) * min(1.0, self.cfg.furniture_density)
        makers = {
            "bookshelf": F.bookshelf, "cabinet": F.cabinet, "plant": F.plant, "floor_lamp": F.floor_lamp,
            "box_stack": F.box_stack, "wardrobe": F.wardrobe, "chair": F.chair,
            "armchair": lambda r: F.sofa(r, seats=1),
            "counter": lambda r: F.counter_run(r, _u(r, 0.8, 1.8), r.random() < 0.5),
            "desk": F.desk,
        }
        for f in self.faces_of(room, 0.5):
            s = f.s0 + _u(rng, 0.0, 0.4)
            while s < f.s1 - 0.3:
                if rng.random() > fill:  # leave a stretch of bare wall
                    s += _u(rng, 0.3, 1.5)
                    continue
                placed = None
                for attempt in range(3):  # the third try is something low, for under a window
                    if attempt < 2:
                        name = names[int(rng.choice(len(names), p=weights / weights.sum()))]
                        item = makers[name](rng)
                    else:
                        name = "low"
                        item = F.cabinet(rng, height=_u(rng, 0.4, 0.58)) if rng.random() < 0.6 else F.plant(rng, True)
                    if s + item.width > f.s1:
                        continue
                    placed = self._at_wall(item, room, f, s + item.width / 2,
                                           check_height=0.95 if item.name == "counter" else None,
                                           clutter=item.name not in ("chair", "armchair"),
                                           prefer=("monitor", "laptop", "books", "lamp") if name == "desk" else ())
                    if placed is not None:
                        break
                if placed is None:
                    s += 0.15
                    continue
                if name == "desk":
                    self._chair_at_desk(room, placed)
                s += item.width + _u(rng, 0.01, 0.15)

    def _at_wall(self, item: F.Item, room: int, f: WallFace, s: float, check_height: float | None = None,
                 **commit) -> Placed | None:
        """Places item with its back to face f, centred at s along it, if the spot is free."""
        gap, margin = _u(self.rng, 0.005, 0.04), 0.03
        yaw = f.yaw_facing_room() + np.deg2rad(_u(self.rng, -1.5, 1.5))
        h = item.height if check_height is None else check_height
        # the margin applies to the sides and the front, not to the back against the wall
        cx, cy = f.point(s, gap + (item.depth + margin) / 2)
        if self.grid.fits(room, cx, cy, item.width + 2 * margin, item.depth + margin, yaw, h, margin=0.0):
            x, y = f.point(s, gap + item.depth / 2)
            return self.commit(item, room, float(x), float(y), yaw, **commit)
        return None

    def _curtains(self, room: int) -> None:
        rng = self.rng
        for f in self.faces_of(room):
            for o in f.segment.openings:
                if o.kind != "window" or rng.random() > 0.45:
                    continue
                long = rng.random() < 0.6
                bottom = 0.02 if long else o.bottom - 0.05
                top = min(self.height - 0.05, o.top + _u(rng, 0.05, 0.25))
                off = _u(rng, 0.04, 0.12)
                for side in ((-1, 1) if rng.random() < 0.7 else ((-1,) if rng.random() < 0.5 else (1,))):
                    w = _u(rng, 0.25, 0.6)
                    a = o.start - 0.1 if side < 0 else o.end + 0.1 - w
                    a += side * _u(rng, -0.05, 0.1) * -1
                    mesh = F.curtain(rng, w, top, bottom)
                    p0 = f.point(a, off)
                    along = np.zeros(2)
                    along[1 - f.segment.axis] = 1.0
                    # curtain frame: local x along the wall, local y away from it
                    R = np.eye(3)
                    R[:2, 0] = along
                    R[:2, 1] = f.normal
                    if np.linalg.det(R) < 0:
                        R[:2, 0] = -along
                        p0 = f.point(a + w, off)
                    self.mesh.extend(mesh, R, (p0[0], p0[1], 0.0))
                    if long:
                        c = p0 + R[:2, 0] * w / 2 + f.normal * 0.04
                        self.grid.mark_rect(self.grid.keep_clear, True, c[0], c[1], w, 0.1,
                                            float(np.arctan2(R[1, 0], R[0, 0])))

    def _desk_with_chair(self, room: int, face: WallFace | None = None) -> None:
        rng = self.rng
        d = self.against_wall(F.desk(rng), room, face=face, tries=3 if face is not None else 30,
                              prefer=("monitor", "laptop", "books", "lamp", "cup"))
        if d is not None:
            self._chair_at_desk(room, d)

    def _chair_at_desk(self, room: int, d: Placed) -> None:
        rng = self.rng
        c = F.chair(rng)
        pull = _u(rng, -0.1, 0.4)
        self.relative(c, room, d, _u(rng, -0.2, 0.2), d.item.depth / 2 + c.depth / 2 + pull - 0.1,
                      np.pi + np.deg2rad(_u(rng, -35, 35)), ignore=(d.oid,), clutter=False)

    def _counters(self, room: int) -> None:
        rng = self.rng
        faces = sorted(self.faces_of(room, 1.4), key=lambda f: -f.length)
        for f in faces[: int(rng.integers(1, 3))]:
            blocked = [(o.start - 0.1, o.end + 0.1) for o in f.segment.openings if o.kind != "window"]
            lo, hi = f.s0 + 0.02, f.s1 - 0.02
            best = (0.0, lo, lo)
            edges = [lo] + [v for b in sorted(blocked) for v in b] + [hi]
            for a, b in zip(edges[::2], edges[1::2], strict=False):
                a, b = max(a, lo), min(b, hi)
                if b - a > best[0]:
                    best = (b - a, a, b)
            length, a, b = best
            if length < 1.2:
                continue
            length = min(length, _u(rng, 1.2, 4.0))
            a = _u(rng, a, max(a, b - length)) if rng.random() < 0.5 else a
            windows = [o for o in f.segment.openings if o.kind == "window" and o.start < a + length and o.end > a]
            uppers = not windows and rng.random() < 0.8
            item = F.counter_run(rng, length, uppers)
            self.against_wall(item, room, face=_sub_face(f, a, a + length), check_height=0.95,
                              prefer=("bowl", "bottle", "cup", "box"))


def _sub_face(f: WallFace, a: float, b: float) -> WallFace:
    return WallFace(f.room, f.segment, f.side, a - 0.021, b + 0.021)


# ----------------------------------------------------------------- the scene


def build_scene(rng: np.random.Generator, cfg: SceneConfig, scene_id: str = "scene") -> Scene:
    """A furnished floor plan drawn from rng."""
    F.set_segments(cfg.cylinder_segments)
    xs, ys, labels = _floor_plan(rng, cfg)
    height = _u(rng, *cfg.wall_height)
    t_lo, t_hi = cfg.wall_thickness
    t_ext, t_int = _u(rng, (t_lo + t_hi) / 2, t_hi), _u(rng, t_lo, (t_lo + t_hi) / 2)
    segments = _wall_segments(xs, ys, labels, t_ext, t_int)
    exterior = [s for s in segments if s.exterior and s.length > 1.5]
    entrance = exterior[int(rng.integers(len(exterior)))] if exterior and rng.random() < 0.35 else None
    for seg in segments:
        _place_openings(rng, seg, height, seg is entrance)
    mesh = MeshBuilder()
    for seg in segments:
        _build_wall(mesh, rng, seg, height)
    # floor and ceiling slabs per plan cell
    for i in range(labels.shape[0]):
        for j in range(labels.shape[1]):
            if labels[i, j] < 0:
                continue
            x0, x1, y0, y1 = xs[i] - 0.05, xs[i + 1] + 0.05, ys[j] - 0.05, ys[j + 1] + 0.05
            mesh.box_between((x0, y0, -0.05), (x1, y1, 0.0))
            mesh.box_between((x0, y0, height), (x1, y1, height + 0.05))
    grid = _Grid(xs, ys, labels)
    faces: list[WallFace] = []
    for seg in segments:
        h = seg.thickness / 2
        for side, room in zip((-1, 1), seg.rooms, strict=True):
            if room < 0:
                continue
            faces.append(WallFace(room, seg, side, seg.s0, seg.s1))
        # walls block the floor, except under doors and passages
        for a, b in _solid_intervals(seg):
            c0, c1 = seg.c - h, seg.c + h
            if seg.axis == 0:
                grid.mark_rect(grid.blocked, True, (c0 + c1) / 2, (a + b) / 2, c1 - c0, b - a, 0.0)
            else:
                grid.mark_rect(grid.blocked, True, (a + b) / 2, (c0 + c1) / 2, b - a, c1 - c0, 0.0)
        for o in seg.openings:
            for side, room in zip((-1, 1), seg.rooms, strict=True):
                if room < 0:
                    continue
                depth = 1.0 if o.kind != "window" else 0.45
                mid = (o.start + o.end) / 2
                c = seg.c + side * (h + depth / 2)
                w = o.end - o.start + (0.2 if o.kind != "window" else 0.0)
                cx, cy = (c, mid) if seg.axis == 0 else (mid, c)
                wx, wy = (depth, w) if seg.axis == 0 else (w, depth)
                if o.kind == "window":
                    grid.mark_rect(grid.sill, o.bottom - 0.03, cx, cy, wx, wy, 0.0)
                else:
                    grid.mark_rect(grid.keep_clear, True, cx, cy, wx, wy, 0.0)
    # shrink faces by the perpendicular walls' thickness at their ends
    for f in faces:
        f.s0 += t_ext / 2 + 0.01
        f.s1 -= t_ext / 2 + 0.01
    _skirting(mesh, rng, faces)
    n_rooms = int(labels.max()) + 1
    furnisher = _Furnisher(rng, grid, faces, mesh, height, cfg)
    room_kinds = []
    for room in range(n_rooms):
        area = float((grid.room == room).sum()) * GRID * GRID
        weights = np.array([3, 2.5, 2.5, 2, 1, 1.2]) if area > 10 else np.array([1, 3, 2.5, 1.5, 1.5, 0.5])
        kind = ROOM_TYPES[int(rng.choice(len(ROOM_TYPES), p=weights / weights.sum()))]
        room_kinds.append(kind)
        if cfg.furniture_density > 0:
            furnisher.furnish(room, kind)
    walkable, clearance = _walkable(grid, 0.4)
    interest = [np.asarray(p) for p in furnisher.interest]
    weights = list(furnisher.interest_weight)
    for f in faces:  # points on the walls, so a walk also looks at bare parts of the room
        for s in np.arange(f.s0 + 0.5, f.s1 - 0.4, 1.2):
            x, y = f.point(s, 0.0)
            interest.append(np.array([x, y, _u(rng, 0.6, 1.8)]))
            weights.append(0.25)
    return Scene(
        scene_id=scene_id,
        mesh=mesh.build(),
        height=height,
        rooms=room_kinds,
        plan_xs=xs,
        plan_ys=ys,
        plan_labels=labels,
        grid_origin=grid.origin,
        walkable=walkable,
        walk_clearance=clearance,
        interest_points=np.array(interest),
        interest_weights=np.array(weights),
        objects=[p.name for p in furnisher.placed],
        segments=segments,
    )


def _solid_intervals(seg: WallSegment) -> list[tuple[float, float]]:
    """Parts of a wall that reach the floor."""
    h = seg.thickness / 2
    out, cursor = [], seg.s0 - h
    for o in seg.openings:
        if o.bottom <= 0.0:
            out.append((cursor, o.start))
            cursor = o.end
    out.append((cursor, seg.s1 + h))
    return [(a, b) for a, b in out if b > a]


def _skirting(mesh: MeshBuilder, rng, faces: list[WallFace]) -> None:
    if rng.random() < 0.3:
        return
    height, depth = _u(rng, 0.05, 0.12), _u(rng, 0.01, 0.02)
    for f in faces:
        cursor = f.s0
        pieces = []
        for o in sorted(f.segment.openings, key=lambda o: o.start):
            if o.bottom <= 0.0:
                pieces.append((cursor, o.start - 0.07))
                cursor = o.end + 0.07
        pieces.append((cursor, f.s1))
        c0, c1 = sorted((f.coord, f.coord + f.side * depth))
        for a, b in pieces:
            _box_along(mesh, f.segment, a, b, 0.0, height, c0, c1)


def _walkable(grid: _Grid, clearance: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the operator may stand: in a room, clear of walls and of furniture."""
    wall_free = (grid.room >= 0) & ~grid.blocked
    d_wall = ndimage.distance_transform_edt(wall_free) * GRID
    low = grid.owner > 0
    tall = low & (grid.top > 1.0)
    d_low = ndimage.distance_transform_edt(~low) * GRID
    d_tall = ndimage.distance_transform_edt(~tall) * GRID
    # clearance: to walls and tall furniture; low furniture (tables, beds) may come 0.15 m closer
    reach = np.where(wall_free, np.minimum(d_wall, np.minimum(d_low + 0.15, d_tall)), 0.0)
    return reach >= clearance - 1e-9, reach

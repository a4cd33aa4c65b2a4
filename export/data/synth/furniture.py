"""Furniture and small objects built from primitives, each with varied dimensions.

Every builder takes a numpy Generator and returns an `Item` in its own frame:
origin at the centre of the footprint on the floor, x along the width, y
along the depth with the front towards +y, z up. `surfaces` are the tops that
small objects can stand on (for clutter), in the same frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .config import DARK, MATTE, SCREEN, SHINY
from .mesh import MeshBuilder, rot_x, rot_y, rot_z

SEG = 12  # cylinder facets; the scene builder may override through `set_segments`


def set_segments(n: int) -> None:
    global SEG
    SEG = max(6, int(n))


@dataclass
class Surface:
    """A horizontal rectangle at height z, centred at (cx, cy), w along x, d along y (item frame)."""

    cx: float
    cy: float
    z: float
    w: float
    d: float
    clearance: float = 0.5  # free height above it


@dataclass
class Item:
    mesh: MeshBuilder
    width: float
    depth: float
    height: float
    surfaces: list[Surface] = field(default_factory=list)
    name: str = ""


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _legs(m: MeshBuilder, rng, w, d, h, inset, size, round_legs: bool, material=MATTE) -> None:
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (w / 2 - inset - size / 2), sy * (d / 2 - inset - size / 2)
            if round_legs:
                m.cylinder((x, y, 0.0), size / 2, h, SEG // 2 + 2, material=material)
            else:
                m.box((x, y, h / 2), (size, size, h), material=material)


# ----------------------------------------------------------------- tables, desks


def table(rng: np.random.Generator, kind: str | None = None) -> Item:
    """Dining / kitchen table: rectangular on 4 legs (with apron), or round on a pedestal."""
    kind = kind or ("round" if rng.random() < 0.25 else "rect")
    m = MeshBuilder()
    h = _u(rng, 0.70, 0.78)
    top_t = _u(rng, 0.025, 0.05)
    if kind == "round":
        r = _u(rng, 0.4, 0.6)
        m.cylinder((0, 0, h - top_t), r, top_t, SEG + 8)
        m.cylinder((0, 0, 0.03), _u(rng, 0.035, 0.06), h - top_t - 0.03, SEG // 2 + 2)
        if rng.random() < 0.5:
            m.cylinder((0, 0, 0), _u(rng, 0.22, 0.32), 0.03, SEG)
        else:  # four-foot base
            for k in range(4):
                a = k * np.pi / 2 + np.pi / 4
                m.box((0.15 * np.cos(a), 0.15 * np.sin(a), 0.02), (0.34, 0.05, 0.04), rot_z(a))
        return Item(m, 2 * r, 2 * r, h, [Surface(0, 0, h, 1.3 * r, 1.3 * r)], "round_table")
    w, d = _u(rng, 0.9, 1.9), _u(rng, 0.65, 1.0)
    m.box((0, 0, h - top_t / 2), (w, d, top_t))
    leg = _u(rng, 0.035, 0.07)
    inset = _u(rng, 0.02, 0.12)
    _legs(m, rng, w, d, h - top_t, inset, leg, rng.random() < 0.35)
    if rng.random() < 0.7:  # apron under the top
        a_h = _u(rng, 0.06, 0.1)
        z = h - top_t - a_h / 2
        m.box((0, d / 2 - inset - leg / 2, z), (w - 2 * inset - 2 * leg, 0.02, a_h))
        m.box((0, -(d / 2 - inset - leg / 2), z), (w - 2 * inset - 2 * leg, 0.02, a_h))
        m.box((w / 2 - inset - leg / 2, 0, z), (0.02, d - 2 * inset - 2 * leg, a_h))
        m.box((-(w / 2 - inset - leg / 2), 0, z), (0.02, d - 2 * inset - 2 * leg, a_h))
    return Item(m, w, d, h, [Surface(0, 0, h, w - 0.1, d - 0.1)], "table")


def coffee_table(rng: np.random.Generator) -> Item:
    m = MeshBuilder()
    w, d, h = _u(rng, 0.7, 1.3), _u(rng, 0.45, 0.75), _u(rng, 0.35, 0.48)
    t = _u(rng, 0.03, 0.06)
    m.box((0, 0, h - t / 2), (w, d, t))
    if rng.random() < 0.5:  # panel ends
        for sx in (-1, 1):
            m.box((sx * (w / 2 - 0.03), 0, (h - t) / 2), (0.04, d - 0.04, h - t))
    else:
        _legs(m, rng, w, d, h - t, 0.03, _u(rng, 0.03, 0.05), rng.random() < 0.5)
    if rng.random() < 0.5:  # lower shelf
        m.box((0, 0, _u(rng, 0.08, 0.15)), (w - 0.12, d - 0.12, 0.02))
    return Item(m, w, d, h, [Surface(0, 0, h, w - 0.1, d - 0.1)], "coffee_table")


def desk(rng: np.random.Generator) -> Item:
    """Desk with a drawer pedestal on one side or panel legs, a modesty panel at the back."""
    m = MeshBuilder()
    w, d, h = _u(rng, 1.0, 1.7), _u(rng, 0.6, 0.8), _u(rng, 0.72, 0.76)
    t = _u(rng, 0.025, 0.04)
    m.box((0, 0, h - t / 2), (w, d, t))
    if rng.random() < 0.5:
        pw = _u(rng, 0.38, 0.45)
        side = 1 if rng.random() < 0.5 else -1
        px = side * (w / 2 - pw / 2 - 0.01)
        m.box((px, 0, (h - t) / 2), (pw, d - 0.04, h - t))
        for k in range(3):  # drawer fronts
            z = 0.08 + k * (h - t - 0.1) / 3
            m.box((px, d / 2 - 0.005, z + 0.1), (pw - 0.02, 0.02, (h - t - 0.1) / 3 - 0.02))
            m.box((px, d / 2 + 0.015, z + 0.17), (0.12, 0.02, 0.015), material=SHINY)
        m.box((-side * (w / 2 - 0.02), 0, (h - t) / 2), (0.03, d - 0.04, h - t))
    else:
        for sx in (-1, 1):
            m.box((sx * (w / 2 - 0.02), 0, (h - t) / 2), (0.03, d - 0.04, h - t))
    m.box((0, -d / 2 + 0.05, h - t - 0.2), (w - 0.08, 0.015, 0.35))
    return Item(m, w, d, h, [Surface(0, 0.03, h, w - 0.1, d - 0.12)], "desk")


# ----------------------------------------------------------------- seating


def chair(rng: np.random.Generator) -> Item:
    """Four-legged chair (solid or slatted back) or an office chair on a star base."""
    m = MeshBuilder()
    mat = DARK if rng.random() < 0.3 else MATTE
    w, d = _u(rng, 0.4, 0.5), _u(rng, 0.4, 0.5)
    sh = _u(rng, 0.42, 0.48)
    st = _u(rng, 0.03, 0.07)
    if rng.random() < 0.3:  # office chair
        m.box((0, 0, sh - st / 2), (w, d, st), material=mat)
        m.cylinder((0, 0, 0.08), 0.025, sh - st - 0.08, 8, material=SHINY)
        for k in range(5):
            a = 2 * np.pi * k / 5 + _u(rng, 0, 1.2)
            m.box((0.15 * np.cos(a), 0.15 * np.sin(a), 0.06), (0.3, 0.04, 0.03), rot_z(a), SHINY)
            m.cylinder((0.29 * np.cos(a), 0.29 * np.sin(a), 0.0), 0.025, 0.05, 6, material=DARK)
        bh = _u(rng, 0.4, 0.6)
        tilt = _u(rng, 0.05, 0.25)
        m.box((0, -d / 2 + 0.03 - np.sin(tilt) * bh / 2, sh + 0.06 + bh / 2),
              (w * 0.95, 0.05, bh), rot_x(-tilt), mat)
        m.box((0, -d / 2 + 0.01, sh + 0.03), (0.05, 0.03, 0.12), material=SHINY)
        if rng.random() < 0.5:  # arm rests
            for sx in (-1, 1):
                m.box((sx * (w / 2 + 0.02), 0, sh + 0.2), (0.05, d * 0.6, 0.03), material=DARK)
                m.box((sx * (w / 2 + 0.02), -0.05, sh + 0.1), (0.03, 0.04, 0.2), material=DARK)
        return Item(m, 0.62, 0.62, sh + bh + 0.06, [], "office_chair")
    leg = _u(rng, 0.025, 0.045)
    _legs(m, rng, w, d, sh - st, 0.01, leg, rng.random() < 0.4, mat)
    m.box((0, 0, sh - st / 2), (w, d, st), material=mat)
    bh = _u(rng, 0.35, 0.5)
    tilt = _u(rng, 0.02, 0.2)
    by = -d / 2 + 0.01 + leg / 2
    if rng.random() < 0.5:  # solid back
        m.box((0, by - np.sin(tilt) * bh / 2, sh + bh / 2), (w, 0.03, bh), rot_x(-tilt), mat)
    else:  # two posts and slats
        for sx in (-1, 1):
            m.box((sx * (w / 2 - 0.02), by - np.sin(tilt) * bh / 2, sh + bh / 2),
                  (0.035, 0.035, bh), rot_x(-tilt), mat)
        for k in range(int(rng.integers(2, 5))):
            z = sh + bh * (0.35 + 0.6 * k / 4)
            m.box((0, by - np.sin(tilt) * (z - sh), z), (w - 0.04, 0.02, 0.05), rot_x(-tilt), mat)
    return Item(m, w, d, sh + bh, [], "chair")


def sofa(rng: np.random.Generator, seats: int | None = None) -> Item:
    """Sofa (or armchair with seats=1): base, cushions, back, arms, pillows; some with a chaise."""
    m = MeshBuilder()
    mat = DARK if rng.random() < 0.35 else MATTE
    seats = seats or int(rng.integers(2, 4))
    arm = _u(rng, 0.08, 0.25)
    seat_w = _u(rng, 0.55, 0.75)
    w = seats * seat_w + 2 * arm
    d = _u(rng, 0.8, 1.0)
    leg_h = _u(rng, 0.03, 0.15)
    base_h = _u(rng, 0.38, 0.46)
    back_t = _u(rng, 0.15, 0.25)
    back_h = _u(rng, 0.75, 0.95)
    arm_h = _u(rng, 0.55, 0.7)
    for sx in (-1, 1):
        for sy in (-1, 1):
            m.cylinder((sx * (w / 2 - 0.06), sy * (d / 2 - 0.06), 0), 0.02, leg_h, 6, material=DARK)
    m.box((0, 0, (leg_h + base_h - 0.1) / 2), (w, d, base_h - 0.1 - leg_h))
    cush_t = _u(rng, 0.1, 0.16)
    for k in range(seats):
        x = -w / 2 + arm + seat_w * (k + 0.5)
        m.box((x, back_t / 2, base_h - 0.1 + cush_t / 2), (seat_w - 0.015, d - back_t - 0.02, cush_t),
              rot_x(_u(rng, -0.03, 0.03)), mat)
        lean = _u(rng, 0.1, 0.3)
        m.box((x, -d / 2 + back_t + 0.06, base_h + 0.25), (seat_w - 0.03, 0.14, 0.42), rot_x(-lean), mat)
    m.box((0, -d / 2 + back_t / 2, (leg_h + back_h) / 2), (w, back_t, back_h - leg_h), material=mat)
    for sx in (-1, 1):
        m.box((sx * (w / 2 - arm / 2), 0.0, (leg_h + arm_h) / 2), (arm, d, arm_h - leg_h), material=mat)
    for _ in range(int(rng.integers(0, seats + 1))):
        x = _u(rng, -w / 2 + arm + 0.2, w / 2 - arm - 0.2)
        m.ellipsoid((x, -d / 2 + back_t + 0.15, base_h + 0.22), (0.2, 0.07, 0.18),
                    rot_z(_u(rng, -0.4, 0.4)) @ rot_x(_u(rng, -0.5, 0.0)))
    depth = d
    if seats >= 3 and rng.random() < 0.3:  # chaise on one end
        cd = _u(rng, 0.6, 0.8)
        side = 1 if rng.random() < 0.5 else -1
        x = side * (w / 2 - arm - seat_w / 2)
        m.box((x, d / 2 + cd / 2, (leg_h + base_h) / 2), (seat_w + arm, cd, base_h - leg_h), material=mat)
        depth = d + cd
        shifted = MeshBuilder()
        shifted.extend(m, None, (0.0, -cd / 2, 0.0))
        m = shifted
    name = "armchair" if seats == 1 else "sofa"
    return Item(m, w, depth, back_h, [], name)


def bed(rng: np.random.Generator) -> Item:
    """Bed frame, mattress, duvet, pillows, headboard (and sometimes a footboard)."""
    m = MeshBuilder()
    w = _u(rng, 0.9, 1.0) if rng.random() < 0.35 else _u(rng, 1.4, 1.8)
    length = _u(rng, 1.95, 2.15)
    frame_h = _u(rng, 0.2, 0.38)
    leg_h = _u(rng, 0.0, 0.12)
    if leg_h > 0.02:
        _legs(m, rng, w, length, leg_h, 0.02, 0.05, False, DARK)
    m.box((0, 0, leg_h + (frame_h - leg_h) / 2), (w, length, frame_h - leg_h))
    mat_t = _u(rng, 0.15, 0.25)
    top = frame_h + mat_t
    m.box((0, 0, frame_h + mat_t / 2), (w - 0.04, length - 0.04, mat_t))
    # duvet: a slightly larger, slightly wavy slab over the lower part
    dl = length * _u(rng, 0.55, 0.8)
    m.box((0, length / 2 - dl / 2, top + 0.03), (w + 0.04, dl, 0.08), rot_x(_u(rng, -0.02, 0.02)))
    if rng.random() < 0.5:  # the duvet hangs over the sides
        for sx in (-1, 1):
            m.box((sx * (w / 2 + 0.03), length / 2 - dl / 2, top - 0.08), (0.02, dl, 0.2))
    n_pillows = 1 if w < 1.2 else 2
    for k in range(n_pillows):
        x = 0.0 if n_pillows == 1 else (k - 0.5) * w / 2
        m.ellipsoid((x + _u(rng, -0.05, 0.05), -length / 2 + 0.25, top + 0.07), (w / (2 * n_pillows) - 0.03, 0.17, 0.08),
                    rot_z(_u(rng, -0.15, 0.15)))
    hb_h = _u(rng, 0.8, 1.25)
    hb_t = _u(rng, 0.04, 0.1)
    m.box((0, -length / 2 - hb_t / 2, hb_h / 2), (w + 0.04, hb_t, hb_h))
    if rng.random() < 0.3:
        m.box((0, length / 2 + 0.02, (top + 0.1) / 2), (w + 0.04, 0.04, top + 0.1))
    return Item(m, w + 0.06, length + hb_t + 0.04, hb_h, [], "bed")


# ----------------------------------------------------------------- storage


def _fill_shelf(m: MeshBuilder, rng, x0, x1, y_back, depth, z, clear) -> None:
    """Books, boxes and gaps along one shelf board, from x0 to x1 at height z."""
    x = x0 + _u(rng, 0.0, 0.1)
    while x < x1 - 0.03:
        r = rng.random()
        if r < 0.55:  # a run of books
            for _ in range(int(rng.integers(3, 15))):
                t = _u(rng, 0.015, 0.06)
                if x + t > x1:
                    break
                bh = min(clear - 0.02, _u(rng, 0.15, 0.32))
                bd = min(depth - 0.02, _u(rng, 0.12, 0.25))
                if bh < 0.08:
                    break
                m.box((x + t / 2, y_back + bd / 2 + 0.01, z + bh / 2), (t * 0.97, bd, bh),
                      rot_y(_u(rng, -0.05, 0.05)), DARK if rng.random() < 0.2 else MATTE)
                x += t
            if rng.random() < 0.3 and x + 0.12 < x1:  # a leaning book
                bh = min(clear - 0.03, 0.25)
                if bh > 0.1:
                    lean = _u(rng, 0.2, 0.5)
                    m.box((x + 0.03 + np.sin(lean) * bh / 2, y_back + 0.1, z + np.cos(lean) * bh / 2),
                          (0.03, 0.17, bh), rot_y(lean))
                x += 0.1
        elif r < 0.75:  # a box or file holder
            bw = _u(rng, 0.1, 0.35)
            bh = min(clear - 0.02, _u(rng, 0.08, 0.3))
            if x + bw < x1 and bh > 0.05:
                m.box((x + bw / 2, y_back + depth / 2, z + bh / 2), (bw, depth * _u(rng, 0.6, 0.95), bh),
                      rot_z(_u(rng, -0.1, 0.1)))
            x += bw + 0.02
        elif r < 0.85:  # a stack of lying books
            bw = _u(rng, 0.15, 0.3)
            zz = z
            for _ in range(int(rng.integers(1, 5))):
                t = _u(rng, 0.02, 0.05)
                if zz + t - z > clear - 0.02 or x + bw > x1:
                    break
                m.box((x + bw / 2, y_back + depth / 2, zz + t / 2), (bw, min(depth - 0.02, 0.2), t),
                      rot_z(_u(rng, -0.2, 0.2)))
                zz += t
            x += bw + 0.03
        elif r < 0.92:  # a vase or jar
            rr = _u(rng, 0.03, 0.07)
            hh = min(clear - 0.02, _u(rng, 0.08, 0.25))
            if hh > 0.05 and x + 2 * rr < x1:
                m.cylinder((x + rr, y_back + depth / 2, z), rr, hh, SEG, radius_top=rr * _u(rng, 0.5, 1.2))
            x += 2 * rr + 0.03
        else:
            x += _u(rng, 0.05, 0.35)  # gap


def bookshelf(rng: np.random.Generator) -> Item:
    """Open shelving with side panels, boards, optional back, filled with books and boxes."""
    m = MeshBuilder()
    w, d, h = _u(rng, 0.6, 1.6), _u(rng, 0.25, 0.4), _u(rng, 0.8, 2.2)
    t = _u(rng, 0.018, 0.035)
    for sx in (-1, 1):
        m.box((sx * (w / 2 - t / 2), 0, h / 2), (t, d, h))
    n = max(2, int(round(h / _u(rng, 0.3, 0.42))))
    plinth = _u(rng, 0.0, 0.08)
    levels = np.linspace(plinth, h - t, n + 1)
    for z in levels:
        m.box((0, 0, z + t / 2), (w - 2 * t, d, t))
    if plinth > 0.01:
        m.box((0, d / 2 - 0.02, plinth / 2), (w - 2 * t, 0.02, plinth))
    has_back = rng.random() < 0.7
    if has_back:
        m.box((0, -d / 2 + 0.005, h / 2), (w, 0.01, h))
    fill = rng.random()
    for z0, z1 in zip(levels[:-1], levels[1:], strict=True):
        if rng.random() < 0.2 + 0.7 * fill:
            _fill_shelf(m, rng, -w / 2 + t, w / 2 - t, -d / 2 + 0.01, d - 0.02, z0 + t, z1 - z0 - t)
    surfaces = [Surface(0, 0, h, w - 0.05, d - 0.05, 0.4)] if h < 1.3 else []
    return Item(m, w, d, h, surfaces, "bookshelf")


def cabinet(rng: np.random.Generator, height: float | None = None) -> Item:
    """Closed cabinet (sideboard, chest of drawers, file cabinet) with door or drawer fronts, handles."""
    m = MeshBuilder()
    w, d = _u(rng, 0.45, 1.4), _u(rng, 0.38, 0.6)
    h = height or _u(rng, 0.6, 1.25)
    plinth = _u(rng, 0.0, 0.1)
    if plinth > 0.03:
        m.box((0, -0.03, plinth / 2), (w - 0.04, d - 0.06, plinth))
    else:
        _legs(m, rng, w, d, 0.08, 0.03, 0.03, True, DARK)
        plinth = 0.08
    m.box((0, 0, plinth + (h - plinth) / 2), (w, d, h - plinth))
    if rng.random() < 0.5:
        m.box((0, 0.005, h + 0.012), (w + 0.02, d + 0.02, 0.025))
    front = d / 2
    if rng.random() < 0.5:  # drawers
        n = int(rng.integers(2, 6))
        dh = (h - plinth - 0.02) / n
        for k in range(n):
            z = plinth + 0.01 + dh * (k + 0.5)
            m.box((0, front + 0.008, z), (w - 0.02, 0.016, dh - 0.012))
            m.box((0, front + 0.025, z + dh * 0.2), (min(0.2, w / 3), 0.015, 0.015), material=SHINY)
    else:  # doors
        n = 1 if w < 0.6 else 2 if w < 1.1 else 3
        dw = (w - 0.02) / n
        for k in range(n):
            x = -w / 2 + 0.01 + dw * (k + 0.5)
            m.box((x, front + 0.008, plinth + (h - plinth) / 2), (dw - 0.008, 0.016, h - plinth - 0.02))
            hx = x + (dw / 2 - 0.05) * (1 if k % 2 == 0 else -1)
            m.box((hx, front + 0.025, plinth + (h - plinth) * 0.75), (0.015, 0.015, 0.12), material=SHINY)
    return Item(m, w, d + 0.03, h, [Surface(0, 0, h + 0.02, w - 0.06, d - 0.06)], "cabinet")


def nightstand(rng: np.random.Generator) -> Item:
    item = cabinet(rng, height=_u(rng, 0.45, 0.62))
    item.name = "nightstand"
    return item


def wardrobe(rng: np.random.Generator) -> Item:
    m = MeshBuilder()
    w, d, h = _u(rng, 0.8, 2.0), _u(rng, 0.55, 0.65), _u(rng, 1.8, 2.3)
    m.box((0, 0, 0.05), (w - 0.04, d - 0.04, 0.1))
    m.box((0, 0, 0.1 + (h - 0.1) / 2), (w, d, h - 0.1))
    n = max(2, int(round(w / 0.5)))
    dw = w / n
    for k in range(n):
        x = -w / 2 + dw * (k + 0.5)
        m.box((x, d / 2 + 0.01, 0.1 + (h - 0.1) / 2), (dw - 0.006, 0.02, h - 0.12))
        hx = x + (dw / 2 - 0.04) * (1 if k % 2 else -1)
        m.cylinder((hx, d / 2 + 0.02, 1.0), 0.008, 0.25, 6, rotation=None, material=SHINY)
    if rng.random() < 0.5:
        m.box((0, 0.01, h + 0.02), (w + 0.03, d + 0.03, 0.04))
    return Item(m, w, d + 0.03, h, [], "wardrobe")


def fridge(rng: np.random.Generator) -> Item:
    m = MeshBuilder()
    w, d, h = _u(rng, 0.55, 0.8), _u(rng, 0.6, 0.72), _u(rng, 1.5, 1.95)
    m.box((0, 0, h / 2 + 0.01), (w, d, h - 0.02), material=SHINY if rng.random() < 0.3 else MATTE)
    split = h * _u(rng, 0.55, 0.7)
    m.box((0, d / 2 + 0.015, split / 2 + 0.01), (w - 0.01, 0.03, split - 0.02))
    m.box((0, d / 2 + 0.015, (h + split) / 2 + 0.01), (w - 0.01, 0.03, h - split - 0.03))
    side = 1 if rng.random() < 0.5 else -1
    m.box((side * (w / 2 - 0.05), d / 2 + 0.05, split + 0.2), (0.025, 0.03, 0.3), material=SHINY)
    m.box((side * (w / 2 - 0.05), d / 2 + 0.05, split - 0.25), (0.025, 0.03, 0.3), material=SHINY)
    return Item(m, w, d + 0.07, h, [Surface(0, 0, h, w - 0.1, d - 0.1, 0.3)], "fridge")


def tv_stand(rng: np.random.Generator) -> Item:
    """Low media cabinet with a flat screen (a screen drops most returns)."""
    m = MeshBuilder()
    w, d, h = _u(rng, 1.0, 1.8), _u(rng, 0.35, 0.5), _u(rng, 0.35, 0.55)
    m.box((0, 0, h / 2 + 0.03), (w, d, h - 0.06))
    _legs(m, rng, w, d, 0.06, 0.04, 0.03, True, DARK)
    if rng.random() < 0.6:
        m.box((w / 4, d / 2 + 0.008, h / 2 + 0.03), (w / 2 - 0.02, 0.016, h - 0.1))
    sw = min(w - 0.1, _u(rng, 0.8, 1.4))
    sh = sw * 0.57
    base = h + 0.02
    m.box((0, -0.02, h + 0.01), (0.3, 0.2, 0.02), material=DARK)
    m.box((0, -0.06, base + 0.06), (0.06, 0.04, 0.12), material=DARK)
    m.box((0, -0.06, base + 0.08 + sh / 2), (sw, 0.05, sh), material=SCREEN)
    return Item(m, w, d, base + 0.08 + sh, [Surface(0, 0.12, h, w - 0.1, d * 0.3, 0.3)], "tv_stand")


def box_stack(rng: np.random.Generator) -> Item:
    """One to four cardboard boxes, stacked askew."""
    m = MeshBuilder()
    z = 0.0
    bw, bd = _u(rng, 0.25, 0.7), _u(rng, 0.25, 0.6)
    foot_w, foot_d = bw, bd
    for k in range(int(rng.integers(1, 5))):
        bh = _u(rng, 0.15, 0.5)
        if k > 0:
            bw, bd = bw * _u(rng, 0.6, 1.05), bd * _u(rng, 0.6, 1.05)
        m.box((_u(rng, -0.04, 0.04), _u(rng, -0.04, 0.04), z + bh / 2), (bw, bd, bh), rot_z(_u(rng, -0.25, 0.25)))
        if rng.random() < 0.3:  # open flap
            m.box((0, bd / 2 + 0.08, z + bh + 0.06), (bw * 0.9, 0.005, 0.16), rot_x(_u(rng, 0.2, 0.7)))
        z += bh
        if z > 1.4:
            break
    return Item(m, foot_w + 0.1, foot_d + 0.1, z, [Surface(0, 0, z, bw * 0.6, bd * 0.6, 0.3)], "boxes")


# ----------------------------------------------------------------- lamps, plants


def floor_lamp(rng: np.random.Generator) -> Item:
    m = MeshBuilder()
    h = _u(rng, 1.35, 1.85)
    m.cylinder((0, 0, 0), _u(rng, 0.1, 0.18), 0.025, SEG, material=DARK)
    if rng.random() < 0.3:  # arc lamp
        m.cylinder((0, 0, 0.02), 0.015, h, 8, material=SHINY)
        reach = _u(rng, 0.4, 0.8)
        m.cylinder((0, 0, h), 0.012, reach, 8, rotation=rot_y(np.pi / 2 - 0.3), material=SHINY)
        tip = (reach * np.cos(0.3), 0, h + reach * np.sin(0.3))
        m.cylinder((tip[0], tip[1], tip[2] - 0.2), 0.08, 0.18, SEG, radius_top=0.2, caps=False)
        return Item(m, 0.4, 0.4, h + 0.3, [], "arc_lamp")
    m.cylinder((0, 0, 0.02), _u(rng, 0.01, 0.02), h - 0.2, 8, material=SHINY)
    rb, rt = _u(rng, 0.16, 0.26), _u(rng, 0.09, 0.16)
    m.cylinder((0, 0, h - _u(rng, 0.2, 0.3)), rb, _u(rng, 0.2, 0.32), SEG, radius_top=rt, caps=False)
    return Item(m, 2 * rb, 2 * rb, h + 0.05, [], "floor_lamp")


def _foliage(m: MeshBuilder, rng, center, spread, n, size) -> None:
    for _ in range(n):
        if rng.random() < 0.55:  # leaf: thin tilted slab
            yaw, tilt = _u(rng, 0, 2 * np.pi), _u(rng, 0.3, 1.3)
            length = size * _u(rng, 1.0, 2.5)
            R = rot_z(yaw) @ rot_y(tilt)
            c = np.asarray(center) + R @ np.array([0, 0, length / 2]) + rng.normal(0, spread * 0.3, 3)
            m.box(c, (size * _u(rng, 0.3, 0.6), 0.01, length), R)
        else:  # clump
            c = np.asarray(center) + rng.normal(0, spread, 3) * [1, 1, 0.6]
            r = size * _u(rng, 0.5, 1.0)
            m.ellipsoid(c, (r, r * _u(rng, 0.6, 1.2), r * _u(rng, 0.6, 1.2)), rot_z(_u(rng, 0, 3)))


def plant(rng: np.random.Generator, small: bool = False) -> Item:
    """Pot with soil, stem and foliage of leaves and clumps."""
    m = MeshBuilder()
    s = _u(rng, 0.3, 0.5) if small else 1.0
    r = _u(rng, 0.1, 0.22) * s
    ph = _u(rng, 0.18, 0.45) * s
    m.cylinder((0, 0, 0), r * _u(rng, 0.65, 0.9), ph, SEG, radius_top=r, caps=False)
    m.cylinder((0, 0, 0), r * 0.7, ph - 0.03, SEG, radius_top=r * 0.95, material=DARK)
    h = ph + _u(rng, 0.2, 1.2) * s
    if h - ph > 0.3:
        m.cylinder((0, 0, ph), 0.012, h - ph, 6)
    _foliage(m, rng, (0, 0, h), _u(rng, 0.12, 0.3) * s, int(rng.integers(6, 16)), _u(rng, 0.08, 0.16) * s)
    return Item(m, 2 * r + 0.2 * s, 2 * r + 0.2 * s, h + 0.2 * s, [], "plant")


def table_lamp(rng: np.random.Generator) -> Item:
    m = MeshBuilder()
    h = _u(rng, 0.3, 0.55)
    m.cylinder((0, 0, 0), _u(rng, 0.05, 0.09), 0.02, SEG)
    m.cylinder((0, 0, 0.02), 0.01, h - 0.15, 6, material=SHINY)
    m.cylinder((0, 0, h - 0.17), _u(rng, 0.1, 0.16), _u(rng, 0.14, 0.2), SEG, radius_top=_u(rng, 0.06, 0.1),
               caps=False)
    return Item(m, 0.28, 0.28, h, [], "table_lamp")


# ----------------------------------------------------------------- kitchen


def counter_run(rng: np.random.Generator, length: float, uppers: bool) -> Item:
    """Base cabinets with a worktop (sink, hob), optionally wall cabinets above, length along x."""
    m = MeshBuilder()
    d = _u(rng, 0.58, 0.66)
    h = _u(rng, 0.86, 0.93)
    top_t = _u(rng, 0.025, 0.045)
    plinth = _u(rng, 0.08, 0.14)
    m.box((0, -0.05, plinth / 2), (length, d - 0.1, plinth))
    body_h = h - top_t - plinth
    m.box((0, -0.01, plinth + body_h / 2), (length, d - 0.02, body_h))
    x = -length / 2
    while x < length / 2 - 0.2:
        mw = min(length / 2 - x, _u(rng, 0.4, 0.8))
        cx = x + mw / 2
        m.box((cx, d / 2 - 0.01, plinth + body_h / 2), (mw - 0.006, 0.02, body_h - 0.006))
        if rng.random() < 0.4:
            m.box((cx, d / 2 + 0.008, plinth + body_h - 0.2), (mw - 0.01, 0.002, 0.004))
        m.box((cx, d / 2 + 0.015, plinth + body_h - 0.06), (min(0.2, mw / 2), 0.015, 0.015), material=SHINY)
        x += mw
    # worktop with a sink hole
    sink_w, sink_d = _u(rng, 0.45, 0.8), _u(rng, 0.38, 0.45)
    sink_x = _u(rng, -length / 2 + sink_w / 2 + 0.1, length / 2 - sink_w / 2 - 0.1) if length > sink_w + 0.3 else None
    zt = h - top_t / 2
    over = 0.03
    if sink_x is None:
        m.box((0, over / 2, zt), (length, d + over, top_t))
    else:
        l0, l1 = sink_x - sink_w / 2, sink_x + sink_w / 2
        m.box(((-length / 2 + l0) / 2, over / 2, zt), (l0 + length / 2, d + over, top_t))
        m.box(((l1 + length / 2) / 2, over / 2, zt), (length / 2 - l1, d + over, top_t))
        y0, y1 = -sink_d / 2, sink_d / 2
        m.box((sink_x, (y1 + d / 2 + over) / 2, zt), (sink_w, d / 2 + over - y1, top_t))
        m.box((sink_x, (y0 - d / 2) / 2, zt), (sink_w, y0 + d / 2, top_t))
        bd = _u(rng, 0.15, 0.22)
        m.box((sink_x, 0, h - bd), (sink_w, sink_d, 0.01), material=SHINY)
        for sx in (-1, 1):
            m.box((sink_x + sx * sink_w / 2, 0, h - bd / 2), (0.01, sink_d, bd), material=SHINY)
        for sy in (-1, 1):
            m.box((sink_x, sy * sink_d / 2, h - bd / 2), (sink_w, 0.01, bd), material=SHINY)
        fy = y0 - 0.06
        m.cylinder((sink_x, fy, h), 0.018, 0.3, 8, material=SHINY)
        m.cylinder((sink_x, fy, h + 0.3), 0.012, 0.2, 8, rotation=rot_x(-np.pi / 2 + 0.4), material=SHINY)
    if rng.random() < 0.6 and length > 1.6:  # hob
        hx = _u(rng, -length / 2 + 0.4, length / 2 - 0.4)
        if sink_x is None or abs(hx - sink_x) > sink_w / 2 + 0.35:
            m.box((hx, 0.0, h + 0.004), (0.58, 0.5, 0.008), material=DARK)
    surfaces = [Surface(0, 0.05, h, length - 0.1, d - 0.15, 0.4)]
    height = h
    if uppers:
        z0 = _u(rng, 1.4, 1.55)
        z1 = _u(rng, 2.05, 2.3)
        ud = _u(rng, 0.3, 0.37)
        ul = length * _u(rng, 0.6, 1.0)
        ux = _u(rng, -(length - ul) / 2, (length - ul) / 2)
        m.box((ux, -d / 2 + ud / 2, (z0 + z1) / 2), (ul, ud, z1 - z0))
        x = ux - ul / 2
        while x < ux + ul / 2 - 0.2:
            mw = min(ux + ul / 2 - x, _u(rng, 0.4, 0.8))
            m.box((x + mw / 2, -d / 2 + ud + 0.01, (z0 + z1) / 2), (mw - 0.006, 0.02, z1 - z0 - 0.006))
            m.box((x + mw / 2 + (mw / 2 - 0.05), -d / 2 + ud + 0.03, z0 + 0.08), (0.015, 0.015, 0.12), material=SHINY)
            x += mw
        height = z1
    return Item(m, length, d + over, height, surfaces, "counter")


# ----------------------------------------------------------------- small objects (clutter)


def _book_stack(rng):
    m = MeshBuilder()
    z = 0.0
    w, d = _u(rng, 0.14, 0.3), _u(rng, 0.1, 0.22)
    for _ in range(int(rng.integers(1, 6))):
        t = _u(rng, 0.015, 0.05)
        m.box((0, 0, z + t / 2), (w * _u(rng, 0.85, 1.1), d * _u(rng, 0.85, 1.1), t), rot_z(_u(rng, -0.3, 0.3)))
        z += t
    return m, max(w, d) + 0.03, max(w, d) + 0.03, z


def _cup(rng):
    m = MeshBuilder()
    r, h = _u(rng, 0.03, 0.05), _u(rng, 0.07, 0.12)
    m.cylinder((0, 0, 0), r * 0.85, h, SEG, radius_top=r, caps=False)
    m.cylinder((0, 0, 0), r * 0.85, 0.005, SEG)
    if rng.random() < 0.6:
        m.box((r + 0.012, 0, h * 0.55), (0.024, 0.01, h * 0.5))
    return m, 2 * r + 0.04, 2 * r + 0.02, h


def _bottle(rng):
    m = MeshBuilder()
    r, h = _u(rng, 0.03, 0.05), _u(rng, 0.15, 0.3)
    m.cylinder((0, 0, 0), r, h * 0.65, SEG, material=SHINY if rng.random() < 0.3 else MATTE)
    m.cylinder((0, 0, h * 0.65), r, h * 0.2, SEG, radius_top=0.013)
    m.cylinder((0, 0, h * 0.85), 0.013, h * 0.15, 8)
    return m, 2 * r, 2 * r, h


def _bowl(rng):
    m = MeshBuilder()
    r0, r1, h = _u(rng, 0.03, 0.06), _u(rng, 0.08, 0.15), _u(rng, 0.05, 0.1)
    m.cylinder((0, 0, 0), r0, h, SEG + 4, radius_top=r1, caps=False)
    m.cylinder((0, 0, 0), r0, 0.005, SEG)
    if rng.random() < 0.5:  # fruit
        for _ in range(int(rng.integers(1, 5))):
            m.ellipsoid((_u(rng, -r0, r0), _u(rng, -r0, r0), h * 0.6), (0.035, 0.035, 0.035), subdivisions=0)
    return m, 2 * r1, 2 * r1, h


def _small_box(rng):
    m = MeshBuilder()
    w, d, h = _u(rng, 0.06, 0.35), _u(rng, 0.06, 0.3), _u(rng, 0.04, 0.3)
    m.box((0, 0, h / 2), (w, d, h))
    return m, max(w, d), max(w, d), h


def _laptop(rng):
    m = MeshBuilder()
    w, d = _u(rng, 0.3, 0.38), _u(rng, 0.21, 0.26)
    m.box((0, 0, 0.01), (w, d, 0.02), material=DARK)
    open_angle = _u(rng, 1.6, 2.1)
    R = rot_x(np.pi - open_angle)
    m.box(np.array([0, -d / 2, 0.02]) + R @ np.array([0, 0.005, d / 2]), (w, 0.008, d), R, SCREEN)
    return m, w, d + 0.1, d


def _monitor(rng):
    m = MeshBuilder()
    w = _u(rng, 0.45, 0.7)
    h = w * _u(rng, 0.55, 0.65)
    m.box((0, 0, 0.01), (_u(rng, 0.18, 0.26), 0.18, 0.02), material=DARK)
    m.box((0, -0.04, 0.12), (0.05, 0.03, 0.22), material=DARK)
    m.box((0, -0.02, 0.1 + h / 2), (w, 0.03, h), rot_x(_u(rng, -0.1, 0.05)), SCREEN)
    if rng.random() < 0.5:  # keyboard in front
        m.box((_u(rng, -0.05, 0.05), 0.25, 0.012), (0.44, 0.14, 0.024), rot_z(_u(rng, -0.1, 0.1)), DARK)
    return m, w, 0.45, h + 0.1


def _vase(rng):
    m = MeshBuilder()
    r, h = _u(rng, 0.04, 0.1), _u(rng, 0.1, 0.35)
    m.cylinder((0, 0, 0), r * 0.7, h * 0.6, SEG, radius_top=r)
    m.cylinder((0, 0, h * 0.6), r, h * 0.4, SEG, radius_top=r * 0.5)
    if rng.random() < 0.5:
        _foliage(m, rng, (0, 0, h + 0.08), 0.05, int(rng.integers(3, 8)), 0.05)
    return m, 2 * r, 2 * r, h + 0.1


def _item_as_clutter(builder: Callable) -> Callable:
    def make(rng):
        item = builder(rng)
        return item.mesh, item.width, item.depth, item.height

    return make


CLUTTER = {
    "books": (_book_stack, 3.0),
    "cup": (_cup, 2.0),
    "bottle": (_bottle, 1.5),
    "bowl": (_bowl, 1.0),
    "box": (_small_box, 2.0),
    "laptop": (_laptop, 0.6),
    "monitor": (_monitor, 0.5),
    "vase": (_vase, 1.0),
    "lamp": (_item_as_clutter(table_lamp), 0.8),
    "plant": (_item_as_clutter(lambda rng: plant(rng, small=True)), 0.8),
}


def clutter_object(rng: np.random.Generator, prefer: tuple[str, ...] = ()) -> tuple[MeshBuilder, float, float, float]:
    """A random small object: (mesh, footprint w, footprint d, height), base centre at the origin."""
    names = list(CLUTTER)
    weights = np.array([CLUTTER[n][1] * (4.0 if n in prefer else 1.0) for n in names])
    name = names[int(rng.choice(len(names), p=weights / weights.sum()))]
    return CLUTTER[name][0](rng)


# ----------------------------------------------------------------- wall-mounted


def wall_item(rng: np.random.Generator, sill_free_height: float) -> Item:
    """Something hung on a wall: frame, whiteboard, wall shelf, clock, radiator, switch.

    The item's back is at y = -depth/2; its z is absolute height above the floor.
    """
    m = MeshBuilder()
    r = rng.random()
    if r < 0.3:  # picture frame
        w, h = _u(rng, 0.25, 1.2), _u(rng, 0.2, 0.9)
        t = _u(rng, 0.015, 0.04)
        z = _u(rng, 1.1, 1.7)
        m.box((0, 0, z), (w, t, h))
        return Item(m, w, t, z + h / 2, [], "picture")
    if r < 0.42:  # whiteboard / pinboard
        w, h = _u(rng, 0.9, 2.0), _u(rng, 0.6, 1.2)
        z = _u(rng, 1.3, 1.6)
        m.box((0, 0, z), (w, 0.02, h))
        m.box((0, 0.04, z - h / 2 - 0.02), (w * 0.9, 0.07, 0.02))
        return Item(m, w, 0.1, z + h / 2, [], "whiteboard")
    if r < 0.62:  # wall shelf with things on it
        w, d = _u(rng, 0.5, 1.4), _u(rng, 0.15, 0.28)
        z = _u(rng, 1.2, 1.9)
        m.box((0, 0, z), (w, d, 0.025))
        for sx in (-1, 1):
            m.box((sx * (w / 2 - 0.1), -d / 2 + 0.01, z - 0.08), (0.02, 0.02, 0.14), material=SHINY)
        _fill_shelf(m, rng, -w / 2, w / 2, -d / 2, d, z + 0.0125, 0.3)
        return Item(m, w, d, z + 0.3, [], "wall_shelf")
    if r < 0.8:  # clock
        rr = _u(rng, 0.12, 0.22)
        z = _u(rng, 1.6, 2.0)
        m.cylinder((0, -0.025, z), rr, 0.05, SEG + 4, rotation=rot_x(-np.pi / 2))
        return Item(m, 2 * rr, 0.05, z + rr, [], "clock")
    if r < 0.86:  # air conditioner high on the wall
        w, h, d = _u(rng, 0.7, 1.0), _u(rng, 0.25, 0.32), _u(rng, 0.18, 0.25)
        z = _u(rng, 2.0, 2.3)
        m.box((0, 0, z), (w, d, h))
        m.box((0, d / 2 + 0.01, z - h / 2 + 0.04), (w * 0.9, 0.02, 0.03), rot_x(0.5))
        return Item(m, w, d, z + h / 2, [], "air_conditioner")
    if r < 0.9:  # coat hooks with coats
        w = _u(rng, 0.4, 1.0)
        z = _u(rng, 1.6, 1.8)
        m.box((0, 0, z), (w, 0.02, 0.08))
        for _ in range(int(rng.integers(1, 4))):
            x = _u(rng, -w / 2 + 0.1, w / 2 - 0.1)
            length = _u(rng, 0.5, 1.0)
            m.box((x, 0.08, z - length / 2), (_u(rng, 0.35, 0.5), _u(rng, 0.08, 0.15), length),
                  rot_z(_u(rng, -0.2, 0.2)), DARK if rng.random() < 0.5 else MATTE)
        return Item(m, w, 0.2, z + 0.05, [], "coats")
    # radiator with fins
    w, h = _u(rng, 0.5, 1.4), _u(rng, 0.35, min(0.65, max(0.36, sill_free_height - 0.2)))
    d = _u(rng, 0.07, 0.12)
    z0 = _u(rng, 0.08, 0.18)
    m.box((0, -d / 4, z0 + h / 2), (w, d / 2, h))
    for k in range(int(w / 0.06)):
        m.box((-w / 2 + 0.03 + k * 0.06, d / 4, z0 + h / 2), (0.012, d / 2, h - 0.02))
    m.cylinder((-w / 2 - 0.03, -0.02, 0.0), 0.01, z0 + 0.05, 6, material=SHINY)
    return Item(m, w, d, z0 + h, [], "radiator")


def curtain(rng: np.random.Generator, width: float, top: float, bottom: float) -> MeshBuilder:
    """Folded curtain: thin vertical slabs zig-zagging along x from 0 to width, hanging from top to bottom."""
    m = MeshBuilder()
    folds = max(2, int(width / _u(rng, 0.08, 0.14)))
    step = width / folds
    depth = _u(rng, 0.03, 0.07)
    h = top - bottom
    for k in range(folds):
        a = np.arctan2(depth, step) * (1 if k % 2 == 0 else -1)
        m.box((step * (k + 0.5), depth / 2, bottom + h / 2), (np.hypot(step, depth), 0.008, h), rot_z(a))
    m.box((width / 2, depth / 2, top + 0.02), (width + 0.1, 0.02, 0.02), material=SHINY)
    return m


def floor_clutter(rng: np.random.Generator) -> Item:
    """Something small on the floor: a bag, a basket, a bin, a stool, a pouf, shoes, a crate."""
    m = MeshBuilder()
    r = rng.random()
    if r < 0.2:  # bag
        w, d, h = _u(rng, 0.25, 0.5), _u(rng, 0.12, 0.25), _u(rng, 0.2, 0.45)
        m.ellipsoid((0, 0, h / 2), (w / 2, d / 2, h / 2), rot_z(_u(rng, -0.3, 0.3)) @ rot_y(_u(rng, -0.2, 0.2)),
                    DARK if rng.random() < 0.5 else MATTE)
        m.cylinder((0, 0, h * 0.8), 0.01, h * 0.4, 6, rotation=rot_y(np.pi / 2 - 0.3))
        return Item(m, w, d, h, [], "bag")
    if r < 0.35:  # basket / bin (open)
        rr, h = _u(rng, 0.12, 0.25), _u(rng, 0.2, 0.45)
        m.cylinder((0, 0, 0), rr * _u(rng, 0.75, 1.0), h, SEG + 4, radius_top=rr, caps=False)
        m.cylinder((0, 0, 0), rr * 0.8, 0.01, SEG + 4)
        return Item(m, 2 * rr, 2 * rr, h, [], "basket")
    if r < 0.5:  # stool
        rr, h = _u(rng, 0.15, 0.2), _u(rng, 0.42, 0.7)
        m.cylinder((0, 0, h - 0.04), rr, 0.04, SEG + 4)
        for k in range(3):
            a = 2 * np.pi * k / 3
            tilt = rot_z(a) @ rot_y(0.1)
            m.cylinder((0.8 * rr * np.cos(a), 0.8 * rr * np.sin(a), 0), 0.014, h - 0.03, 6, rotation=tilt, material=SHINY)
        return Item(m, 2 * rr + 0.1, 2 * rr + 0.1, h, [Surface(0, 0, h, rr, rr, 0.3)], "stool")
    if r < 0.62:  # pouf
        rr, h = _u(rng, 0.2, 0.3), _u(rng, 0.3, 0.45)
        m.cylinder((0, 0, 0), rr, h, SEG + 4, material=DARK if rng.random() < 0.4 else MATTE)
        return Item(m, 2 * rr, 2 * rr, h, [], "pouf")
    if r < 0.75:  # shoes
        for k in range(int(rng.integers(1, 4))):
            x = k * 0.22 - 0.2
            for side in (-1, 1):
                m.box((x + side * 0.05, _u(rng, -0.03, 0.03), 0.045), (0.09, 0.27, 0.09), rot_z(_u(rng, -0.2, 0.2)), DARK)
        return Item(m, 0.7, 0.35, 0.1, [], "shoes")
    # crate / storage box with items
    w, d, h = _u(rng, 0.3, 0.6), _u(rng, 0.25, 0.45), _u(rng, 0.2, 0.4)
    t = 0.015
    m.box((0, 0, t / 2), (w, d, t))
    for sx in (-1, 1):
        m.box((sx * (w / 2 - t / 2), 0, h / 2), (t, d, h))
    for sy in (-1, 1):
        m.box((0, sy * (d / 2 - t / 2), h / 2), (w, t, h))
    for _ in range(int(rng.integers(0, 4))):
        mesh, a, b, c = _small_box(rng)
        if a < w - 0.04 and b < d - 0.04:
            m.extend(mesh, rot_z(_u(rng, -0.5, 0.5)), (_u(rng, -0.3, 0.3) * (w - a), _u(rng, -0.3, 0.3) * (d - b), t))
    return Item(m, w, d, h, [], "crate")


def ceiling_lamp(rng: np.random.Generator, ceiling: float) -> MeshBuilder:
    """A pendant or a flat ceiling light, in scene height coordinates (origin under it on the floor)."""
    m = MeshBuilder()
    if rng.random() < 0.5:
        drop = _u(rng, 0.3, 0.9)
        m.cylinder((0, 0, ceiling - drop), 0.006, drop, 6)
        rb, rt = _u(rng, 0.12, 0.3), _u(rng, 0.04, 0.12)
        m.cylinder((0, 0, ceiling - drop - 0.2), rb, 0.2, SEG, radius_top=rt, caps=False)
    else:
        m.cylinder((0, 0, ceiling - 0.08), _u(rng, 0.15, 0.35), 0.08, SEG)
    return m

"""Triangle meshes built from primitives (boxes, cylinders, frusta, ellipsoids), in numpy.

A `MeshBuilder` collects primitives in its own frame; another builder can take
them in under a rigid placement. `build()` gives one `TriMesh` with a material
id per triangle, and `TriMesh.raycasting_scene()` hands it to open3d.
Triangle winding is not relied on (the sensor uses |cos| of the incidence).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import MATTE

_BOX_CORNERS = np.array(
    [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=np.float64
)
_BOX_TRIANGLES = np.array(
    [
        [0, 1, 3], [0, 3, 2],  # x-
        [4, 6, 7], [4, 7, 5],  # x+
        [0, 4, 5], [0, 5, 1],  # y-
        [2, 3, 7], [2, 7, 6],  # y+
        [0, 2, 6], [0, 6, 4],  # z-
        [1, 5, 7], [1, 7, 3],  # z+
    ],
    dtype=np.int64,
)


def rot_z(yaw: float) -> np.ndarray:
    """Rotation (3, 3) about z by yaw radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    t = (1.0 + 5.0**0.5) / 2.0
    verts = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
             [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    faces = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
             [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
             [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = [np.array(v, dtype=np.float64) / np.linalg.norm(v) for v in verts]
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def midpoint(a: int, b: int, cache: dict = cache) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new_faces = []
        for a, b, c in faces:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            new_faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = new_faces
    return np.array(verts), np.array(faces, dtype=np.int64)


_SPHERES = {n: _icosphere(n) for n in (0, 1)}


@dataclass
class TriMesh:
    """vertices (V, 3) float64, triangles (T, 3) int64, materials (T,) int16."""

    vertices: np.ndarray
    triangles: np.ndarray
    materials: np.ndarray

    def raycasting_scene(self):
        """An open3d RaycastingScene holding this mesh (geometry id 0; primitive id = triangle row)."""
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(self.vertices.astype(np.float32)),
            o3d.core.Tensor(self.triangles.astype(np.uint32)),
        )
        return scene

    def sample_points(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n points (n, 3) uniformly on the surface (area-weighted)."""
        tri = self.vertices[self.triangles]
        areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        rows = rng.choice(len(tri), size=n, p=areas / areas.sum())
        u, v = rng.random(n), rng.random(n)
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        t = tri[rows]
        return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


class MeshBuilder:
    """Collects primitives; coordinates in metres in the builder's own frame."""

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._triangles: list[np.ndarray] = []
        self._materials: list[np.ndarray] = []

    def __len__(self) -> int:
        return sum(len(t) for t in self._triangles)

    def add(self, vertices: np.ndarray, triangles: np.ndarray, material: int = MATTE) -> None:
        """Raw vertices (V, 3) and triangles (T, 3) indexing them."""
        self._vertices.append(np.asarray(vertices, dtype=np.float64))
        self._triangles.append(np.asarray(triangles, dtype=np.int64))
        self._materials.append(np.full(len(triangles), material, dtype=np.int16))

    def box(self, center, size, rotation: np.ndarray | None = None, material: int = MATTE) -> None:
        """Box of edge lengths size (3,) centred at center (3,), optionally rotated (3, 3)."""
        size = np.asarray(size, dtype=np.float64)
        if np.any(size <= 0):
            return
        corners = _BOX_CORNERS * size
        if rotation is not None:
            corners = corners @ np.asarray(rotation).T
        self.add(corners + np.asarray(center, dtype=np.float64), _BOX_TRIANGLES, material)

    def box_between(self, lo, hi, material: int = MATTE) -> None:
        """Axis-aligned box from corner lo (3,) to corner hi (3,)."""
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        self.box((lo + hi) / 2, hi - lo, None, material)

    def cylinder(self, base, radius: float, height: float, segments: int = 12,
                 radius_top: float | None = None, rotation: np.ndarray | None = None,
                 material: int = MATTE, caps: bool = True) -> None:
        """Cylinder (or frustum if radius_top differs) standing on base (3,) along +z (then rotated)."""
        radius_top = radius if radius_top is None else radius_top
        angles = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
        ring = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        bottom = ring * radius
        top = ring * radius_top + [0.0, 0.0, height]
        verts = [bottom, top]
        i = np.arange(segments)
        j = (i + 1) % segments
        tris = [np.stack([i, j, segments + j], 1), np.stack([i, segments + j, segments + i], 1)]
        if caps:
            verts.append(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, height]]))
            c0, c1 = 2 * segments, 2 * segments + 1
            tris.append(np.stack([np.full(segments, c0), j, i], 1))
            if radius_top > 0:
                tris.append(np.stack([np.full(segments, c1), segments + i, segments + j], 1))
        verts = np.concatenate(verts)
        if rotation is not None:
            verts = verts @ np.asarray(rotation).T
        self.add(verts + np.asarray(base, dtype=np.float64), np.concatenate(tris), material)

    def ellipsoid(self, center, radii, rotation: np.ndarray | None = None,
                  material: int = MATTE, subdivisions: int = 1) -> None:
        """Low-poly ellipsoid (icosphere scaled by radii (3,))."""
        verts, faces = _SPHERES[subdivisions]
        verts = verts * np.asarray(radii, dtype=np.float64)
        if rotation is not None:
            verts = verts @ np.asarray(rotation).T
        self.add(verts + np.asarray(center, dtype=np.float64), faces, material)

    def extend(self, other: MeshBuilder, rotation: np.ndarray | None = None,
               translation=(0.0, 0.0, 0.0)) -> None:
        """Takes in another builder's primitives, placed by p -> rotation @ p + translation."""
        translation = np.asarray(translation, dtype=np.float64)
        for verts in other._vertices:
            moved = verts @ rotation.T if rotation is not None else verts
            self._vertices.append(moved + translation)
        self._triangles.extend(other._triangles)
        self._materials.extend(other._materials)

    def build(self) -> TriMesh:
        if not self._vertices:
            return TriMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int16))
        offsets = np.cumsum([0] + [len(v) for v in self._vertices[:-1]])
        return TriMesh(
            np.concatenate(self._vertices),
            np.concatenate([t + o for t, o in zip(self._triangles, offsets, strict=True)]),
            np.concatenate(self._materials),
        )

"""Triangle-mesh primitives for the synthetic world, built in numpy.

A :class:`Mesh` is vertices (N, 3), triangles (M, 3) and a material index per triangle, so an
object made of parts keeps one array per quantity. Primitives come with their base at z = 0 or
centred as documented; :meth:`Mesh.transformed` places them. Winding is not relied upon: the
renderer shades both sides of every face.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    vertices: np.ndarray      # (N, 3) float64
    triangles: np.ndarray     # (M, 3) int64
    materials: np.ndarray     # (M,) int64, index into the owner's material list

    @staticmethod
    def empty() -> "Mesh":
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64))

    def transformed(self, R=None, t=(0.0, 0.0, 0.0)) -> "Mesh":
        v = self.vertices if R is None else self.vertices @ np.asarray(R).T
        return Mesh(v + np.asarray(t, dtype=np.float64), self.triangles, self.materials)

    def with_material(self, material: int) -> "Mesh":
        return Mesh(self.vertices, self.triangles, np.full(len(self.triangles), material, np.int64))

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


def merge(meshes: list[Mesh]) -> Mesh:
    meshes = [m for m in meshes if len(m.triangles)]
    if not meshes:
        return Mesh.empty()
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)]),
        np.concatenate([m.materials for m in meshes]),
    )


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


_BOX_TRIS = np.array([
    [0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
    [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5],
], dtype=np.int64)


def box(size, center=(0.0, 0.0, 0.0), material: int = 0) -> Mesh:
    """An axis-aligned box of full ``size`` (sx, sy, sz) centred at ``center``."""
    h = np.asarray(size, dtype=np.float64) / 2.0
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    v = signs * h + np.asarray(center, dtype=np.float64)
    return Mesh(v, _BOX_TRIS.copy(), np.full(12, material, np.int64))


def frustum(r_bottom: float, r_top: float, height: float, center=(0.0, 0.0, 0.0),
            segments: int = 20, material: int = 0, capped: bool = True) -> Mesh:
    """A z-axis cylinder / cone frustum with its base centre at ``center``."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    bottom = ring * r_bottom
    top = ring * r_top + [0.0, 0.0, height]
    v = [bottom, top]
    i = np.arange(segments)
    j = (i + 1) % segments
    tris = [np.stack([i, j, i + segments], 1), np.stack([j, j + segments, i + segments], 1)]
    if capped:
        v.append(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, height]]))
        cb, ct = 2 * segments, 2 * segments + 1
        tris.append(np.stack([np.full(segments, cb), j, i], 1))
        tris.append(np.stack([np.full(segments, ct), i + segments, j + segments], 1))
    tri = np.concatenate(tris).astype(np.int64)
    verts = np.concatenate(v) + np.asarray(center, dtype=np.float64)
    return Mesh(verts, tri, np.full(len(tri), material, np.int64))


def cylinder(radius: float, height: float, center=(0.0, 0.0, 0.0), segments: int = 20,
             material: int = 0) -> Mesh:
    return frustum(radius, radius, height, center, segments, material)


def ellipsoid(radii, center=(0.0, 0.0, 0.0), rings: int = 10, segments: int = 16,
              material: int = 0) -> Mesh:
    """An ellipsoid with semi-axes ``radii`` centred at ``center`` (a sphere for equal radii)."""
    th = np.linspace(0.0, np.pi, rings + 1)
    ph = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    unit = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    v = unit * np.asarray(radii, dtype=np.float64) + np.asarray(center, dtype=np.float64)
    r, s = np.meshgrid(np.arange(rings), np.arange(segments), indexing="ij")
    a = r * segments + s
    b = r * segments + (s + 1) % segments
    c = a + segments
    d = b + segments
    tri = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return Mesh(v, tri.astype(np.int64), np.full(len(tri), material, np.int64))


def sphere(radius: float, center=(0.0, 0.0, 0.0), material: int = 0) -> Mesh:
    return ellipsoid((radius, radius, radius), center, material=material)

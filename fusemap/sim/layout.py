"""Placing models in a room: against walls, on walls, in groups, on surfaces, under tables.

The :class:`Room` knows its size, the camera's path corridor (kept free of furniture so the
passive trajectory never passes through an object) and what is already placed. Placement is
rejection sampling with a bounded number of tries; an optional object that does not fit is left
out, which is how variations differ in their object sets as well as their placements.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusemap.sim.mesh import Mesh, rot_z
from fusemap.sim.objects import ObjectModel, Surface

WALLS = ("north", "south", "east", "west")
# yaw that turns a model's back (+y) towards each wall
_WALL_YAW = {"north": 0.0, "south": np.pi, "east": -np.pi / 2, "west": np.pi / 2}


@dataclass
class Placed:
    """An object in the map frame. ``instance`` is 0 for background furniture."""
    instance: int
    cls: str
    mesh: Mesh
    materials: list
    surfaces: list[Surface] = field(default_factory=list)   # map-frame, axis-aligned
    tags: set[str] = field(default_factory=set)
    items: list[tuple[float, float, float, float]] = field(default_factory=list)  # footprints on its surfaces

    @property
    def bounds(self):
        return self.mesh.bounds

    def footprint(self, pad: float = 0.0) -> tuple[float, float, float, float]:
        lo, hi = self.mesh.bounds
        return lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad


def _overlap(a, b) -> bool:
    return a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]


def _posed(model: ObjectModel, yaw: float, xy, z: float = 0.0) -> tuple[Mesh, list[Surface]]:
    """The model turned by ``yaw`` (a multiple of 90 degrees keeps surfaces axis-aligned) with the
    centre of its footprint at ``xy`` and its lowest point at height ``z``."""
    R = rot_z(yaw)
    m = model.mesh.transformed(R)
    lo, hi = m.bounds
    shift = np.array([xy[0] - (lo[0] + hi[0]) / 2, xy[1] - (lo[1] + hi[1]) / 2, z - lo[2]])
    surfaces = []
    for s in model.surfaces:
        corners = np.array([[x, y, s.z] for x in s.x for y in s.y]) @ R.T + shift
        surfaces.append(Surface((corners[:, 0].min(), corners[:, 0].max()), (corners[:, 1].min(), corners[:, 1].max()),
                                float(corners[0, 2])))
    return m.transformed(None, shift), surfaces


class Room:
    def __init__(self, width: float, depth: float, height: float, rng: np.random.Generator,
                 corridor_margin: float, clearance: float = 0.45):
        self.width, self.depth, self.height = width, depth, height
        self.rng = rng
        self.objects: list[Placed] = []
        self.clearance = clearance
        self.path_radii = (width / 2 - corridor_margin, depth / 2 - corridor_margin)
        self.path = superellipse(self.path_radii[0], self.path_radii[1], 400)
        self._next_instance = 1

    # -- bookkeeping ------------------------------------------------------------------------
    def _free(self, fp, floor: bool = True) -> bool:
        if not self._inside_room(fp) or (floor and not self._free_of_path(fp)):
            return False
        return not any(_overlap(fp, o.footprint()) for o in self.objects if "floor" in o.tags or not floor)

    def add(self, model: ObjectModel, mesh: Mesh, surfaces, tags) -> Placed:
        instance = 0 if model.cls == "background" else self._next_instance
        if instance:
            self._next_instance += 1
        p = Placed(instance, model.cls, mesh, model.materials, surfaces, set(tags))
        self.objects.append(p)
        return p

    # -- placement strategies ---------------------------------------------------------------
    def against_wall(self, model: ObjectModel, wall: str | None = None, gap: float = 0.02,
                     tries: int = 40, along: float | None = None, tags=()) -> Placed | None:
        """Back to a wall, standing on the floor."""
        for _ in range(tries):
            w = wall or WALLS[int(self.rng.integers(0, 4))]
            yaw = _WALL_YAW[w]
            mesh, _ = _posed(model, yaw, (0, 0))
            lo, hi = mesh.bounds
            sx, sy = hi[0] - lo[0], hi[1] - lo[1]
            span = (self.width if w in ("north", "south") else self.depth) / 2
            half_along = (sx if w in ("north", "south") else sy) / 2
            if half_along > span - 0.05:
                return None
            t = along if along is not None else float(self.rng.uniform(-span + half_along + 0.05, span - half_along - 0.05))
            if w == "north":
                xy = (t, self.depth / 2 - gap - sy / 2)
            elif w == "south":
                xy = (t, -self.depth / 2 + gap + sy / 2)
            elif w == "east":
                xy = (self.width / 2 - gap - sx / 2, t)
            else:
                xy = (-self.width / 2 + gap + sx / 2, t)
            mesh, surfaces = _posed(model, yaw, xy)
            lo, hi = mesh.bounds
            if self._free((lo[0], hi[0], lo[1], hi[1])):
                return self.add(model, mesh, surfaces, {"floor", "wall:" + w, *tags})
            if along is not None:
                return None
        return None

    def on_wall(self, model: ObjectModel, z: float, wall: str | None = None, tries: int = 40, tags=()) -> Placed | None:
        """Hung on a wall with its lowest point at height ``z`` (TVs, clocks)."""
        for _ in range(tries):
            w = wall or WALLS[int(self.rng.integers(0, 4))]
            yaw = _WALL_YAW[w]
            mesh, _ = _posed(model, yaw, (0, 0))
            lo, hi = mesh.bounds
            sx, sy = hi[0] - lo[0], hi[1] - lo[1]
            span = (self.width if w in ("north", "south") else self.depth) / 2
            half_along = (sx if w in ("north", "south") else sy) / 2
            t = float(self.rng.uniform(-span + half_along + 0.3, span - half_along - 0.3))
            xy = {"north": (t, self.depth / 2 - sy / 2), "south": (t, -self.depth / 2 + sy / 2),
                  "east": (self.width / 2 - sx / 2, t), "west": (-self.width / 2 + sx / 2, t)}[w]
            mesh, _ = _posed(model, yaw, xy, z)
            lo, hi = mesh.bounds
            box3 = (lo, hi)
            clash = False
            for o in self.objects:
                olo, ohi = o.bounds
                if np.all(box3[0] < ohi + 0.05) and np.all(olo - 0.05 < box3[1]):
                    clash = True
                    break
            if not clash:
                return self.add(model, mesh, [], {"wall_mounted", "wall:" + w, *tags})
        return None

    def on_floor(self, model: ObjectModel, xy, yaw: float = 0.0, tags=(), check: bool = True) -> Placed | None:
        mesh, surfaces = _posed(model, yaw, xy)
        lo, hi = mesh.bounds
        if check and not self._free((lo[0], hi[0], lo[1], hi[1])):
            return None
        return self.add(model, mesh, surfaces, {"floor", *tags})

    def free_floor(self, model: ObjectModel, region: str = "any", tries: int = 60, tags=()) -> Placed | None:
        """Anywhere on the floor: ``inner`` (inside the path loop), ``outer`` (between path and walls)."""
        a, b = self.path_radii
        for _ in range(tries):
            yaw = float(self.rng.uniform(0, 2 * np.pi)) if model.cls in ("person", "potted plant") else \
                float(self.rng.integers(0, 4)) * np.pi / 2
            if region == "inner":
                xy = (self.rng.uniform(-a, a) * 0.8, self.rng.uniform(-b, b) * 0.8)
            else:
                xy = (self.rng.uniform(-self.width / 2, self.width / 2), self.rng.uniform(-self.depth / 2, self.depth / 2))
            p = self.on_floor(model, xy, yaw, tags)
            if p is not None:
                return p
        return None

    def on_surface(self, support: Placed, model: ObjectModel, near: Placed | None = None, tries: int = 40,
                   tags=(), yaw: float | None = None) -> Placed | None:
        """Standing on one of ``support``'s surfaces, apart from what is there already, or, with
        ``near``, right beside that item (a few millimetres to 2 cm away: the touching hard case)."""
        if not support.surfaces:
            return None
        for _ in range(tries):
            s = support.surfaces[int(self.rng.integers(0, len(support.surfaces)))]
            turn = float(self.rng.uniform(0, 2 * np.pi)) if yaw is None else yaw
            mesh, _ = _posed(model, turn, (0, 0))
            lo, hi = mesh.bounds
            sx, sy = hi[0] - lo[0], hi[1] - lo[1]
            if near is not None:
                nlo, nhi = near.bounds
                if abs(nlo[2] - s.z) > 0.02:
                    return None
                gap = float(self.rng.uniform(0.003, 0.02))
                side = int(self.rng.integers(0, 4))
                cx = [nhi[0] + gap + sx / 2, nlo[0] - gap - sx / 2, (nlo[0] + nhi[0]) / 2, (nlo[0] + nhi[0]) / 2][side]
                cy = [(nlo[1] + nhi[1]) / 2, (nlo[1] + nhi[1]) / 2, nhi[1] + gap + sy / 2, nlo[1] - gap - sy / 2][side]
            else:
                if sx > s.x[1] - s.x[0] or sy > s.y[1] - s.y[0]:
                    continue
                cx = float(self.rng.uniform(s.x[0] + sx / 2, s.x[1] - sx / 2))
                cy = float(self.rng.uniform(s.y[0] + sy / 2, s.y[1] - sy / 2))
            fp = (cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2)
            if fp[0] < s.x[0] or fp[1] > s.x[1] or fp[2] < s.y[0] or fp[3] > s.y[1]:
                continue
            if any(_overlap(fp, f) for f in support.items):
                continue
            m, _ = _posed(model, turn, (cx, cy), s.z)
            # keep below the next shelf level
            above = [o.z for o in support.surfaces if o.z > s.z + 0.01]
            if above and m.bounds[1][2] > min(above) - 0.01 - 0.02:
                continue
            support.items.append(fp)
            return self.add(model, m, [], {"on:" + support.cls, *tags})
        return None

    def table_group(self, table: ObjectModel, chairs: list[ObjectModel], xy, yaw: float = 0.0,
                    tuck: float = 0.0, tags=()) -> Placed | None:
        """A table with chairs around its long sides (and ends), facing it; ``tuck`` pushes
        chairs that far under the table top (the objects-under-tables case)."""
        t = self.on_floor(table, xy, yaw, tags)
        if t is None:
            return None
        lo, hi = t.bounds
        slots = []
        long_x = (hi[0] - lo[0]) >= (hi[1] - lo[1])
        n_long = max(1, int(((hi[0] - lo[0]) if long_x else (hi[1] - lo[1])) / 0.75))
        for k in range(n_long):
            f = (k + 0.5) / n_long
            if long_x:
                x = lo[0] + f * (hi[0] - lo[0])
                slots += [((x, lo[1]), 0.0, "y-"), ((x, hi[1]), np.pi, "y+")]
            else:
                y = lo[1] + f * (hi[1] - lo[1])
                slots += [((lo[0], y), -np.pi / 2, "x-"), ((hi[0], y), np.pi / 2, "x+")]
        order = self.rng.permutation(len(slots))
        for chair_model, si in zip(chairs, order):
            (ex, ey), cyaw, side = slots[si]
            size = chair_model.size
            d = size[1] / 2 - tuck
            off = {"y-": (0, -d), "y+": (0, d), "x-": (-d, 0), "x+": (d, 0)}[side]
            # chairs face the table: their back (+y local) points away from it
            face = {"y-": np.pi, "y+": 0.0, "x-": np.pi / 2, "x+": -np.pi / 2}[side]
            mesh, _ = _posed(chair_model, face, (ex + off[0], ey + off[1]))
            clo, chi = mesh.bounds
            fp = (clo[0], chi[0], clo[1], chi[1])
            if not self._inside_room(fp):
                continue
            others = [o for o in self.objects if "floor" in o.tags and o is not t]
            if any(_overlap(fp, o.footprint()) for o in others):
                continue
            if not self._free_of_path(fp):
                continue
            self.add(chair_model, mesh, [], {"floor", "at_table", *(["under_table"] if tuck > 0 else [])})
        return t

    def tucked(self, model: ObjectModel, xy, yaw: float, table: Placed) -> Placed | None:
        """On the floor at ``xy``, allowed to reach under ``table`` but clear of everything else."""
        mesh, _ = _posed(model, yaw, xy)
        lo, hi = mesh.bounds
        fp = (lo[0], hi[0], lo[1], hi[1])
        if not self._inside_room(fp) or not self._free_of_path(fp):
            return None
        if any(_overlap(fp, o.footprint()) for o in self.objects if "floor" in o.tags and o is not table):
            return None
        return self.add(model, mesh, [], {"floor", "under_table"})

    def _inside_room(self, fp) -> bool:
        return -self.width / 2 <= fp[0] and fp[1] <= self.width / 2 and -self.depth / 2 <= fp[2] and fp[3] <= self.depth / 2

    def _free_of_path(self, fp) -> bool:
        c = self.clearance
        return not ((self.path[:, 0] > fp[0] - c) & (self.path[:, 0] < fp[1] + c) &
                    (self.path[:, 1] > fp[2] - c) & (self.path[:, 1] < fp[3] + c)).any()

    def under(self, table: Placed, model: ObjectModel, tags=()) -> Placed | None:
        """On the floor beneath a table's top, between its legs."""
        lo, hi = table.bounds
        for _ in range(30):
            mesh, _ = _posed(model, float(self.rng.uniform(0, 2 * np.pi)), (0, 0))
            mlo, mhi = mesh.bounds
            sx, sy = mhi[0] - mlo[0], mhi[1] - mlo[1]
            if sx > (hi[0] - lo[0]) * 0.6 or sy > (hi[1] - lo[1]) * 0.6:
                return None
            x = float(self.rng.uniform(lo[0] + 0.15 + sx / 2, hi[0] - 0.15 - sx / 2))
            y = float(self.rng.uniform(lo[1] + 0.15 + sy / 2, hi[1] - 0.15 - sy / 2))
            fp = (x - sx / 2, x + sx / 2, y - sy / 2, y + sy / 2)
            blocked = [o for o in self.objects if "floor" in o.tags and o is not table]
            if any(_overlap(fp, o.footprint()) for o in blocked):
                continue
            m = mesh.transformed(None, (x - (mlo[0] + mhi[0]) / 2, y - (mlo[1] + mhi[1]) / 2, -mlo[2]))
            return self.add(model, m, [], {"under_table", *tags})
        return None


def superellipse(a: float, b: float, n: int, exponent: float = 4.0) -> np.ndarray:
    """(n, 2) points evenly spaced by arc length on |x/a|^e + |y/b|^e = 1."""
    t = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    c, s = np.cos(t), np.sin(t)
    p = np.stack([a * np.sign(c) * np.abs(c) ** (2 / exponent), b * np.sign(s) * np.abs(s) ** (2 / exponent)], 1)
    seg = np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1)
    arc = np.concatenate([[0], np.cumsum(seg)])
    want = np.linspace(0, arc[-1], n, endpoint=False)
    closed = np.vstack([p, p[:1]])
    return np.stack([np.interp(want, arc, closed[:, 0]), np.interp(want, arc, closed[:, 1])], 1)

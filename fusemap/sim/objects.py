"""Procedural models of the 30 BenchBot classes and of the background furniture.

Every builder takes a random generator and returns an :class:`ObjectModel` in its local frame:
base centred on the origin at z = 0, z up, the front facing -y (so an object whose back is to a
wall at +y needs no turn). Sizes are drawn from real-world ranges; colours and pattern scales
vary per instance. ``surfaces`` are the rectangles small objects may stand on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusemap.sim import materials as mat
from fusemap.sim.mesh import Mesh, box, cylinder, ellipsoid, frustum, merge, rot_x, rot_y, rot_z, sphere


@dataclass
class Surface:
    """A horizontal rectangle at height ``z`` (local frame) that small objects may stand on."""
    x: tuple[float, float]
    y: tuple[float, float]
    z: float


@dataclass
class ObjectModel:
    cls: str                      # a class-list name, or "background" for furniture like shelves
    mesh: Mesh
    materials: list[mat.Material]
    surfaces: list[Surface] = field(default_factory=list)

    @property
    def size(self) -> np.ndarray:
        lo, hi = self.mesh.bounds
        return hi - lo


def _model(cls: str, parts: list[Mesh], materials: list[mat.Material], surfaces=()) -> ObjectModel:
    return ObjectModel(cls, merge(parts), materials, list(surfaces))


def u(rng, lo, hi) -> float:
    return float(rng.uniform(lo, hi))


# --- kitchen and table-top objects -------------------------------------------------------------

def bottle(rng):
    r, h = u(rng, 0.03, 0.045), u(rng, 0.2, 0.32)
    glass = mat.make(rng, mat.pick(rng, [(0.2, 0.5, 0.25), (0.45, 0.3, 0.12), (0.55, 0.75, 0.85), (0.85, 0.85, 0.9)]))
    label = mat.make(rng, mat.pick(rng, [(0.9, 0.9, 0.85), (0.8, 0.2, 0.15), (0.2, 0.3, 0.7)]), "stripes", 0.4, (0.01, 0.03))
    body = 0.6 * h
    return _model("bottle", [
        cylinder(r, body * 0.35, material=0), cylinder(r, body * 0.4, (0, 0, body * 0.35), material=1),
        cylinder(r, body * 0.25, (0, 0, body * 0.75), material=0),
        frustum(r, r * 0.35, 0.2 * h, (0, 0, body), material=0),
        cylinder(r * 0.35, 0.2 * h, (0, 0, 0.8 * h), segments=12, material=0),
    ], [glass, label])


def cup(rng):
    r, h = u(rng, 0.035, 0.05), u(rng, 0.08, 0.11)
    m = mat.make(rng, mat.pick(rng, mat.CERAMIC), mat.pick(rng, ["plain", "stripes"]), 0.3)
    return _model("cup", [frustum(r * 0.85, r, h, material=0),
                          box((0.012, 0.03, h * 0.6), (r + 0.012, 0, h * 0.5), material=0)], [m])


def knife(rng):
    L = u(rng, 0.2, 0.3)
    blade = mat.make(rng, mat.pick(rng, mat.METAL), amount=0.03)
    handle = mat.make(rng, mat.pick(rng, [(0.1, 0.1, 0.1), (0.45, 0.3, 0.18)]))
    return _model("knife", [box((L * 0.6, 0.022, 0.004), (L * 0.2, 0, 0.002), 0),
                            box((L * 0.4, 0.024, 0.018), (-L * 0.3, 0, 0.009), 1)], [blade, handle])


def bowl(rng):
    r, h = u(rng, 0.07, 0.12), u(rng, 0.05, 0.08)
    m = mat.make(rng, mat.pick(rng, mat.CERAMIC), mat.pick(rng, ["plain", "checker"]), 0.25)
    return _model("bowl", [frustum(r * 0.5, r, h, material=0)], [m])


def wine_glass(rng):
    h = u(rng, 0.17, 0.23)
    m = mat.make(rng, (0.82, 0.86, 0.9), amount=0.03)
    return _model("wine glass", [cylinder(0.035, 0.004, material=0),
                                 cylinder(0.005, h * 0.5, (0, 0, 0.004), segments=8, material=0),
                                 frustum(0.022, 0.04, h * 0.5, (0, 0, h * 0.5), material=0)], [m])


def fork(rng):
    L = u(rng, 0.17, 0.21)
    m = mat.make(rng, mat.pick(rng, mat.METAL), amount=0.03)
    return _model("fork", [box((L * 0.65, 0.014, 0.006), (-L * 0.175, 0, 0.003), 0),
                           box((L * 0.35, 0.026, 0.006), (L * 0.325, 0, 0.003), 0)], [m])


def spoon(rng):
    L = u(rng, 0.15, 0.2)
    m = mat.make(rng, mat.pick(rng, mat.METAL), amount=0.03)
    return _model("spoon", [box((L * 0.65, 0.013, 0.006), (-L * 0.175, 0, 0.003), 0),
                            ellipsoid((L * 0.17, 0.022, 0.008), (L * 0.33, 0, 0.008), 6, 12, 0)], [m])


def banana(rng):
    L = u(rng, 0.16, 0.22)
    m = mat.make(rng, (0.93, 0.8, 0.2), "noise", 0.15, (0.01, 0.02), amount=0.04)
    parts = []
    for k, a in enumerate(np.linspace(-0.6, 0.6, 4)):
        c = (np.sin(a) * L * 0.6, (1 - np.cos(a)) * L * 0.6 - L * 0.1, 0.02)
        parts.append(ellipsoid((0.02, L * 0.17, 0.018), c, 6, 10, 0).transformed(None) )
        parts[-1] = Mesh(((parts[-1].vertices - c) @ rot_z(-a + np.pi / 2).T) + c, parts[-1].triangles,
                         parts[-1].materials)
    return _model("banana", parts, [m])


def _fruit(cls, rng, rgb, r_range):
    r = u(rng, *r_range)
    skin = mat.make(rng, rgb, "noise", 0.12, (0.005, 0.015), amount=0.05)
    stem = mat.make(rng, (0.3, 0.22, 0.1))
    return _model(cls, [sphere(r, (0, 0, r), 0), cylinder(0.003, 0.012, (0, 0, r * 1.9), 6, 1)], [skin, stem])


def apple(rng):
    return _fruit("apple", rng, mat.pick(rng, [(0.75, 0.1, 0.1), (0.5, 0.75, 0.2), (0.85, 0.3, 0.15)]), (0.035, 0.045))


def orange(rng):
    return _fruit("orange", rng, (0.95, 0.55, 0.1), (0.035, 0.045))


def cake(rng):
    r, h = u(rng, 0.09, 0.14), u(rng, 0.07, 0.12)
    sponge = mat.make(rng, mat.pick(rng, [(0.85, 0.7, 0.45), (0.4, 0.22, 0.12), (0.95, 0.8, 0.85)]), "stripes", 0.2, (0.01, 0.02))
    icing = mat.make(rng, mat.pick(rng, [(0.97, 0.95, 0.92), (0.95, 0.6, 0.7), (0.35, 0.2, 0.1)]))
    plate = mat.make(rng, (0.93, 0.93, 0.93))
    return _model("cake", [cylinder(r * 1.25, 0.01, material=2), cylinder(r, h * 0.8, (0, 0, 0.01), 24, 0),
                           cylinder(r * 1.01, h * 0.2, (0, 0, 0.01 + h * 0.8), 24, 1)], [sponge, icing, plate])


def potted_plant(rng):
    r, hp = u(rng, 0.1, 0.18), u(rng, 0.2, 0.35)
    total = u(rng, 0.5, 1.3)
    pot = mat.make(rng, mat.pick(rng, [(0.7, 0.35, 0.2), (0.9, 0.9, 0.88), (0.2, 0.2, 0.22)]), "stripes", 0.1)
    leaf = mat.make(rng, mat.pick(rng, [(0.15, 0.45, 0.15), (0.25, 0.55, 0.2), (0.1, 0.35, 0.18)]), "noise", 0.35, (0.02, 0.05))
    parts = [frustum(r * 0.75, r, hp, material=0)]
    fh = total - hp
    for _ in range(int(rng.integers(3, 7))):
        rr = np.array([u(rng, 0.6, 1.3) * r, u(rng, 0.6, 1.3) * r, fh * u(rng, 0.25, 0.45)])
        c = (u(rng, -0.5, 0.5) * r, u(rng, -0.5, 0.5) * r, hp + u(rng, 0.3, 0.65) * fh)
        rr[2] = min(rr[2], c[2] - hp + 0.02, total - c[2])
        parts.append(ellipsoid(rr, c, 6, 10, 1))
    return _model("potted plant", parts, [pot, leaf])


# --- electronics ------------------------------------------------------------------------------

def mouse(rng):
    m = mat.make(rng, mat.pick(rng, mat.PLASTIC))
    return _model("mouse", [ellipsoid((0.032, 0.058, 0.019), (0, 0, 0.019), 6, 12, 0)], [m])


def keyboard(rng):
    w, d = u(rng, 0.42, 0.46), u(rng, 0.13, 0.16)
    case = mat.make(rng, mat.pick(rng, [(0.12, 0.12, 0.13), (0.85, 0.85, 0.86)]))
    keys = mat.make(rng, case.color, "checker", 0.5, (0.018, 0.02))
    return _model("keyboard", [box((w, d, 0.018), (0, 0, 0.009), 0),
                               box((w * 0.94, d * 0.85, 0.008), (0, 0, 0.022), 1)], [case, keys])


def laptop(rng):
    w, d, t = u(rng, 0.32, 0.38), u(rng, 0.22, 0.26), u(rng, 0.015, 0.02)
    shell = mat.make(rng, mat.pick(rng, [(0.7, 0.7, 0.72), (0.15, 0.15, 0.16), (0.35, 0.35, 0.38)]), amount=0.03)
    keys = mat.make(rng, (0.1, 0.1, 0.1), "checker", 0.4, (0.015, 0.02))
    screen = mat.make(rng, mat.pick(rng, [(0.2, 0.35, 0.6), (0.1, 0.1, 0.15), (0.5, 0.6, 0.7)]), "noise", 0.3, (0.03, 0.06), emissive=0.5)
    opening = np.radians(u(rng, 95, 120))
    lid = merge([box((w, d, 0.006), (0, d / 2, 0.003), 0), box((w * 0.92, d * 0.88, 0.002), (0, d / 2, 0.007), 2)])
    lid = lid.transformed(rot_x(-opening + np.pi), (0, 0, 0)).transformed(None, (0, d / 2, t))
    return _model("laptop", [box((w, d, t), (0, 0, t / 2), 0),
                             box((w * 0.85, d * 0.45, 0.002), (0, -d * 0.05, t + 0.001), 1), lid],
                  [shell, keys, screen])


def cell_phone(rng):
    case = mat.make(rng, mat.pick(rng, mat.PLASTIC))
    screen = mat.make(rng, (0.05, 0.05, 0.08), emissive=0.2)
    w, d = u(rng, 0.065, 0.078), u(rng, 0.135, 0.16)
    return _model("cell phone", [box((w, d, 0.008), (0, 0, 0.004), 0), box((w * 0.9, d * 0.9, 0.001), (0, 0, 0.0085), 1)],
                  [case, screen])


def book(rng, standing: bool = False):
    w, d, t = u(rng, 0.14, 0.22), u(rng, 0.2, 0.29), u(rng, 0.015, 0.05)
    cover = mat.make(rng, mat.pick(rng, [(0.6, 0.1, 0.1), (0.1, 0.2, 0.5), (0.15, 0.4, 0.2), (0.85, 0.75, 0.3), (0.2, 0.2, 0.2)]), "stripes", 0.2, (0.02, 0.06))
    pages = mat.make(rng, (0.93, 0.91, 0.85), "stripes", 0.08, (0.002, 0.004))
    parts = [box((w, d, t * 0.12), (0, 0, t * 0.06), 0), box((w, d, t * 0.12), (0, 0, t * 0.94), 0),
             box((w * 0.97, d * 0.97, t * 0.76), (w * 0.015, 0, t * 0.5), 1),
             box((t * 0.12, d, t), (-w / 2 + t * 0.06, 0, t / 2), 0)]
    model = _model("book", parts, [cover, pages])
    if standing:   # spine out (-y), standing on its bottom edge
        model.mesh = model.mesh.transformed(rot_y(np.pi / 2) @ rot_z(np.pi / 2)).transformed(None, (0, 0, 0))
        lo, _ = model.mesh.bounds
        model.mesh = model.mesh.transformed(None, (0, 0, -lo[2]))
    return model


def clock(rng):
    r, t = u(rng, 0.12, 0.18), u(rng, 0.035, 0.05)
    rim = mat.make(rng, mat.pick(rng, [(0.1, 0.1, 0.1), (0.6, 0.45, 0.25), (0.75, 0.75, 0.75)]))
    face = mat.make(rng, (0.95, 0.95, 0.92))
    hands = mat.make(rng, (0.05, 0.05, 0.05))
    parts = [cylinder(r, t, material=0), cylinder(r * 0.9, 0.002, (0, 0, t), 24, 1),
             box((0.008, r * 0.6, 0.002), (0, r * 0.3, t + 0.002), 2), box((r * 0.45, 0.008, 0.002), (r * 0.22, 0, t + 0.002), 2)]
    m = merge(parts).transformed(rot_x(np.pi / 2))          # face towards -y, hangs on a wall at +y
    m = m.transformed(None, (0, t, r))
    return ObjectModel("clock", m, [rim, face, hands])


def tv(rng, mounted: bool = True):
    if mounted:
        w = u(rng, 0.95, 1.45)
    else:
        w = u(rng, 0.5, 0.65)
    h, t = w * u(rng, 0.56, 0.6), u(rng, 0.035, 0.06)
    frame = mat.make(rng, mat.pick(rng, [(0.06, 0.06, 0.07), (0.2, 0.2, 0.22)]), amount=0.02)
    screen = mat.make(rng, mat.pick(rng, [(0.1, 0.12, 0.2), (0.3, 0.4, 0.6), (0.05, 0.05, 0.05)]), "noise", 0.4, (0.05, 0.15), emissive=0.6)
    panel = [box((w, t, h), (0, 0, h / 2), 0), box((w * 0.95, 0.004, h * 0.92), (0, -t / 2 - 0.002, h / 2), 1)]
    if mounted:
        return _model("tv", panel, [frame, screen])
    lift = u(rng, 0.08, 0.15)
    panel = [p.transformed(None, (0, 0, lift)) for p in panel]
    return _model("tv", panel + [box((0.05, 0.04, lift), (0, 0.01, lift / 2), 0), box((0.25, 0.18, 0.015), (0, 0, 0.0075), 0)],
                  [frame, screen])


def microwave(rng):
    w, d, h = u(rng, 0.45, 0.55), u(rng, 0.34, 0.4), u(rng, 0.27, 0.32)
    body = mat.make(rng, mat.pick(rng, [(0.85, 0.85, 0.86), (0.12, 0.12, 0.13), (0.6, 0.6, 0.62)]), amount=0.03)
    window = mat.make(rng, (0.08, 0.08, 0.09), "checker", 0.3, (0.004, 0.006))
    panel = mat.make(rng, (0.2, 0.2, 0.22))
    return _model("microwave", [box((w, d, h), (0, 0, h / 2), 0),
                                box((w * 0.62, 0.004, h * 0.7), (-w * 0.13, -d / 2 - 0.002, h / 2), 1),
                                box((w * 0.2, 0.004, h * 0.8), (w * 0.36, -d / 2 - 0.002, h / 2), 2)],
                  [body, window, panel], [Surface((-w / 2 + 0.05, w / 2 - 0.05), (-d / 2 + 0.05, d / 2 - 0.05), h)])


def toaster(rng):
    w, d, h = u(rng, 0.25, 0.3), u(rng, 0.15, 0.19), u(rng, 0.18, 0.21)
    body = mat.make(rng, mat.pick(rng, mat.METAL + [(0.7, 0.1, 0.1)]), amount=0.03)
    dark = mat.make(rng, (0.05, 0.05, 0.05))
    return _model("toaster", [box((w, d, h), (0, 0, h / 2), 0), box((w * 0.7, 0.025, 0.004), (0, -d * 0.2, h + 0.001), 1),
                              box((w * 0.7, 0.025, 0.004), (0, d * 0.2, h + 0.001), 1),
                              box((0.02, 0.03, 0.02), (w / 2 + 0.01, 0, h * 0.7), 1)], [body, dark])


def refrigerator(rng):
    w, d, h = u(rng, 0.6, 0.8), u(rng, 0.65, 0.75), u(rng, 1.7, 1.95)
    body = mat.make(rng, mat.pick(rng, [(0.92, 0.92, 0.92), (0.7, 0.7, 0.72), (0.15, 0.15, 0.16)]), amount=0.03)
    trim = mat.make(rng, (0.3, 0.3, 0.32))
    split = h * u(rng, 0.6, 0.7)
    return _model("refrigerator", [box((w, d, h), (0, 0, h / 2), 0), box((w, 0.006, 0.01), (0, -d / 2 - 0.003, split), 1),
                                   box((0.03, 0.04, 0.3), (w * 0.38, -d / 2 - 0.02, split + 0.25), 1),
                                   box((0.03, 0.04, 0.3), (w * 0.38, -d / 2 - 0.02, split - 0.25), 1)], [body, trim])


def oven(rng):
    w, d, h = u(rng, 0.58, 0.62), u(rng, 0.58, 0.64), u(rng, 0.85, 0.92)
    body = mat.make(rng, mat.pick(rng, [(0.9, 0.9, 0.9), (0.65, 0.65, 0.67), (0.1, 0.1, 0.1)]), amount=0.03)
    glass = mat.make(rng, (0.05, 0.05, 0.06))
    top = mat.make(rng, (0.08, 0.08, 0.08), "checker", 0.2, (0.1, 0.15))
    return _model("oven", [box((w, d, h), (0, 0, h / 2), 0), box((w * 0.7, 0.004, h * 0.35), (0, -d / 2 - 0.002, h * 0.4), 1),
                           box((w * 0.7, 0.03, 0.02), (0, -d / 2 - 0.03, h * 0.68), 1),
                           box((w * 0.96, d * 0.96, 0.01), (0, 0, h + 0.005), 2)], [body, glass, top])


def sink(rng):
    w, d, h = u(rng, 0.6, 0.9), u(rng, 0.5, 0.6), u(rng, 0.82, 0.88)
    cab = mat.make(rng, mat.pick(rng, mat.WOOD + [(0.9, 0.9, 0.9)]), "grain", 0.1, (0.01, 0.03))
    steel = mat.make(rng, mat.pick(rng, mat.METAL + [(0.95, 0.95, 0.95)]), amount=0.02)
    basin = mat.make(rng, (0.4, 0.42, 0.45))
    return _model("sink", [box((w, d, h - 0.03), (0, 0, (h - 0.03) / 2), 0), box((w, d, 0.03), (0, 0, h - 0.015), 1),
                           box((w * 0.7, d * 0.6, 0.002), (0, -d * 0.05, h + 0.001), 2),
                           cylinder(0.015, 0.25, (0, d * 0.38, h), 10, 1), box((0.03, 0.16, 0.03), (0, d * 0.3, h + 0.24), 1)],
                  [cab, steel, basin])


# --- furniture ---------------------------------------------------------------------------------

def chair(rng):
    s, hs = u(rng, 0.42, 0.5), u(rng, 0.42, 0.48)
    hb = u(rng, 0.35, 0.5)
    frame = mat.make(rng, mat.pick(rng, mat.WOOD + mat.METAL[:1] + [(0.1, 0.1, 0.1)]), "grain", 0.1, (0.01, 0.03))
    seat = mat.make(rng, mat.pick(rng, mat.FABRIC), "noise", 0.15, (0.005, 0.01))
    if rng.random() < 0.5:   # four-legged chair
        leg = 0.035
        parts = [box((leg, leg, hs), (x * (s / 2 - leg / 2), y * (s / 2 - leg / 2), hs / 2), 0)
                 for x in (-1, 1) for y in (-1, 1)]
    else:                    # office chair: star base and post
        parts = [cylinder(0.03, hs - 0.05, (0, 0, 0.05), 10, 0)]
        for k in range(5):
            a = 2 * np.pi * k / 5
            parts.append(box((0.3, 0.04, 0.04), (0, 0, 0.05)).transformed(rot_z(a), (0.15 * np.cos(a), 0.15 * np.sin(a), 0)).with_material(0))
    parts += [box((s, s, 0.05), (0, 0, hs + 0.025), 1), box((s, 0.05, hb), (0, s / 2 - 0.025, hs + 0.05 + hb / 2), 1)]
    return _model("chair", parts, [frame, seat])


def table(rng, kind: str = "dining"):
    sizes = {"dining": ((1.2, 1.8), (0.8, 1.0), (0.72, 0.76)), "coffee": ((0.9, 1.2), (0.5, 0.7), (0.4, 0.46)),
             "desk": ((1.2, 1.6), (0.6, 0.8), (0.72, 0.76)), "side": ((0.45, 0.6), (0.45, 0.6), (0.5, 0.65)),
             "conference": ((3.6, 4.4), (1.3, 1.6), (0.72, 0.76)), "boardroom": ((5.0, 6.0), (1.5, 1.8), (0.72, 0.76))}
    (lw, ww, hh) = sizes[kind]
    L, W, H = u(rng, *lw), u(rng, *ww), u(rng, *hh)
    top_t = 0.04
    wood = mat.make(rng, mat.pick(rng, mat.WOOD + [(0.92, 0.92, 0.9), (0.25, 0.25, 0.27)]), "grain", 0.12, (0.01, 0.04))
    legs = mat.make(rng, mat.pick(rng, mat.METAL + [(0.12, 0.12, 0.12)]))
    parts = [box((L, W, top_t), (0, 0, H - top_t / 2), 0)]
    inset, leg = 0.08, 0.05
    xs = [-L / 2 + inset, L / 2 - inset] + ([0.0] if L > 2.5 else [])
    for x in xs:
        for y in (-W / 2 + inset, W / 2 - inset):
            parts.append(box((leg, leg, H - top_t), (x, y, (H - top_t) / 2), 1))
    return _model("table", parts, [wood, legs], [Surface((-L / 2 + 0.05, L / 2 - 0.05), (-W / 2 + 0.05, W / 2 - 0.05), H)])


def couch(rng):
    L, D = u(rng, 1.6, 2.3), u(rng, 0.8, 0.95)
    hs, hb, arm = u(rng, 0.4, 0.46), u(rng, 0.75, 0.9), u(rng, 0.12, 0.2)
    fab = mat.make(rng, mat.pick(rng, mat.FABRIC), "noise", 0.12, (0.004, 0.01))
    cush = mat.make(rng, fab.color, "noise", 0.2, (0.004, 0.01), amount=0.04)
    parts = [box((L, D, hs - 0.1), (0, 0, (hs - 0.1) / 2), 0), box((L, 0.2, hb), (0, D / 2 - 0.1, hb / 2), 0),
             box((arm, D, hs + 0.2), (-L / 2 + arm / 2, 0, (hs + 0.2) / 2), 0), box((arm, D, hs + 0.2), (L / 2 - arm / 2, 0, (hs + 0.2) / 2), 0)]
    n = 2 if L < 2.0 else 3
    cw = (L - 2 * arm) / n
    for k in range(n):
        parts.append(box((cw - 0.01, D - 0.22, 0.1), (-L / 2 + arm + cw * (k + 0.5), -0.1, hs - 0.05), 1))
    return _model("couch", parts, [fab, cush])


def bed(rng, width=(1.0, 1.8), sideways: bool = False):
    """A bed; ``sideways`` turns it so its long side is its back (a day bed along a wall)."""
    W, L = u(rng, *width), u(rng, 1.95, 2.1)
    frame = mat.make(rng, mat.pick(rng, mat.WOOD), "grain", 0.12, (0.01, 0.04))
    sheet = mat.make(rng, mat.pick(rng, [(0.92, 0.92, 0.9), (0.6, 0.7, 0.85), (0.8, 0.7, 0.6)]), "stripes", 0.15, (0.05, 0.12))
    pillow = mat.make(rng, (0.95, 0.95, 0.93))
    parts = [box((W, L, 0.3), (0, 0, 0.15), 0), box((W * 0.98, L * 0.97, 0.22), (0, -L * 0.01, 0.41), 1),
             box((W, 0.06, 1.0), (0, L / 2 - 0.03, 0.5), 0)]
    for x in ([0.0] if W < 1.3 else [-W * 0.24, W * 0.24]):
        parts.append(ellipsoid((min(0.3, W * 0.22), 0.17, 0.07), (x, L / 2 - 0.3, 0.58), 6, 12, 2))
    model = _model("bed", parts, [frame, sheet, pillow])
    if sideways:
        model.mesh = model.mesh.transformed(rot_z(np.pi / 2))
    return model


def toilet(rng):
    white = mat.make(rng, (0.95, 0.95, 0.94), amount=0.02)
    seat = mat.make(rng, mat.pick(rng, [(0.95, 0.95, 0.94), (0.2, 0.2, 0.2)]), amount=0.02)
    return _model("toilet", [frustum(0.13, 0.19, 0.38, (0, -0.08, 0), 20, 0),
                             cylinder(0.2, 0.03, (0, -0.1, 0.38), 20, 1), box((0.42, 0.18, 0.4), (0, 0.2, 0.55), 0)],
                  [white, seat])


def person(rng):
    h = u(rng, 1.55, 1.9)
    skin = mat.make(rng, mat.pick(rng, [(0.95, 0.8, 0.68), (0.75, 0.55, 0.4), (0.45, 0.3, 0.2)]))
    shirt = mat.make(rng, mat.pick(rng, mat.FABRIC + [(0.8, 0.8, 0.8)]), mat.pick(rng, ["plain", "stripes", "checker"]), 0.3, (0.02, 0.05))
    pants = mat.make(rng, mat.pick(rng, [(0.15, 0.18, 0.3), (0.2, 0.2, 0.2), (0.5, 0.45, 0.35)]), "noise", 0.1)
    leg_h, torso_h = 0.47 * h, 0.33 * h
    head_r = 0.065 * h
    sw = 0.23 * h
    parts = [cylinder(0.065, leg_h, (-0.09, 0, 0), 12, 2), cylinder(0.065, leg_h, (0.09, 0, 0), 12, 2),
             ellipsoid((sw / 2, 0.12, torso_h / 2), (0, 0, leg_h + torso_h / 2), 8, 14, 1),
             cylinder(0.045, torso_h * 0.95, (-sw / 2 - 0.04, 0, leg_h + 0.02), 10, 1),
             cylinder(0.045, torso_h * 0.95, (sw / 2 + 0.04, 0, leg_h + 0.02), 10, 1),
             sphere(head_r, (0, 0, h - head_r), 0)]
    return _model("person", parts, [skin, shirt, pants])


# --- background furniture (rendered, never in the ground truth) ----------------------------------

def shelf(rng, width=None, height=None):
    W = width or u(rng, 0.8, 1.2)
    H = height or u(rng, 1.4, 2.0)
    D = u(rng, 0.3, 0.38)
    wood = mat.make(rng, mat.pick(rng, mat.WOOD + [(0.9, 0.9, 0.88)]), "grain", 0.12, (0.01, 0.03))
    levels = np.linspace(0.02, H - 0.02, int(rng.integers(3, 6)))
    parts = [box((0.02, D, H), (-W / 2 + 0.01, 0, H / 2), 0), box((0.02, D, H), (W / 2 - 0.01, 0, H / 2), 0),
             box((W, 0.015, H), (0, D / 2 - 0.0075, H / 2), 0)]
    surfaces = []
    for z in levels:
        parts.append(box((W, D, 0.02), (0, 0, z), 0))
        if z < H - 0.1:
            surfaces.append(Surface((-W / 2 + 0.04, W / 2 - 0.04), (-D / 2 + 0.03, D / 2 - 0.05), z + 0.01))
    return ObjectModel("background", merge(parts), [wood], surfaces)


def counter(rng, length: float):
    D, H = u(rng, 0.58, 0.64), u(rng, 0.88, 0.92)
    cab = mat.make(rng, mat.pick(rng, mat.WOOD + [(0.9, 0.9, 0.9), (0.3, 0.35, 0.4)]), "grain", 0.08, (0.01, 0.03))
    top = mat.make(rng, mat.pick(rng, [(0.2, 0.2, 0.2), (0.85, 0.84, 0.8), (0.5, 0.45, 0.4)]), "noise", 0.15, (0.003, 0.008))
    return ObjectModel("background", merge([box((length, D - 0.04, H - 0.04), (0, 0.02, (H - 0.04) / 2), 0),
                                            box((length, D, 0.04), (0, 0, H - 0.02), 1)]), [cab, top],
                       [Surface((-length / 2 + 0.05, length / 2 - 0.05), (-D / 2 + 0.06, D / 2 - 0.05), H)])


def cabinet(rng):
    W, D, H = u(rng, 0.4, 0.8), u(rng, 0.35, 0.5), u(rng, 0.5, 0.8)
    m = mat.make(rng, mat.pick(rng, mat.WOOD + [(0.85, 0.85, 0.85)]), "grain", 0.1, (0.01, 0.03))
    return ObjectModel("background", box((W, D, H), (0, 0, H / 2), 0), [m], [Surface((-W / 2 + 0.04, W / 2 - 0.04), (-D / 2 + 0.04, D / 2 - 0.04), H)])


BUILDERS = {
    "bottle": bottle, "cup": cup, "knife": knife, "bowl": bowl, "wine glass": wine_glass, "fork": fork,
    "spoon": spoon, "banana": banana, "apple": apple, "orange": orange, "cake": cake,
    "potted plant": potted_plant, "mouse": mouse, "keyboard": keyboard, "laptop": laptop,
    "cell phone": cell_phone, "book": book, "clock": clock, "chair": chair, "table": table,
    "couch": couch, "bed": bed, "toilet": toilet, "tv": tv, "microwave": microwave,
    "toaster": toaster, "refrigerator": refrigerator, "oven": oven, "sink": sink, "person": person,
}

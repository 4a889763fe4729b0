"""What real rooms hold besides our 30 classes (``World.build(..., clutter=True)``): papers and
stacks of them, cables, cardboard boxes, bags, cabinets and odds and ends on shelves. All of it is
background: rendered, in no object's instance, never in the ground truth, so both models learn to
call it ``background``. Placed after the room's own furniture and objects from a random stream
of its own, so the rest of the room is the same with or without it.
"""

from __future__ import annotations

import numpy as np

from fusemap.sim import materials as mat
from fusemap.sim.layout import Room
from fusemap.sim.mesh import box, cylinder, ellipsoid, merge, rot_z
from fusemap.sim.objects import ObjectModel, cabinet

PAPER = [(0.93, 0.93, 0.9), (0.95, 0.92, 0.8), (0.85, 0.88, 0.92)]
CARDBOARD = [(0.62, 0.48, 0.32), (0.55, 0.42, 0.3), (0.7, 0.6, 0.45)]
DARK = [(0.08, 0.08, 0.09), (0.2, 0.18, 0.16), (0.12, 0.15, 0.22)]
ODDS = [(0.8, 0.2, 0.15), (0.2, 0.5, 0.8), (0.9, 0.8, 0.2), (0.3, 0.6, 0.3), (0.6, 0.6, 0.62)]


def u(rng, lo, hi) -> float:
    return float(rng.uniform(lo, hi))


def paper(rng) -> ObjectModel:
    """A sheet or a stack of sheets, printed (stripes of text)."""
    h = 0.002 if rng.random() < 0.6 else u(rng, 0.01, 0.06)
    m = mat.make(rng, mat.pick(rng, PAPER), "stripes", 0.25, (0.006, 0.012), amount=0.02)
    return ObjectModel("background", box((u(rng, 0.2, 0.23), u(rng, 0.28, 0.31), h), (0, 0, h / 2), 0), [m])


def cable(rng) -> ObjectModel:
    """A cable lying in a few straight runs."""
    m = mat.make(rng, mat.pick(rng, DARK + [(0.9, 0.9, 0.9)]), amount=0.02)
    parts, x, y, turn = [], 0.0, 0.0, u(rng, 0, np.pi)
    for _ in range(int(rng.integers(2, 5))):
        length = u(rng, 0.15, 0.45)
        c, s = np.cos(turn), np.sin(turn)
        parts.append(box((length, 0.008, 0.008), (0, 0, 0.004), 0).transformed(rot_z(turn), (x + c * length / 2, y + s * length / 2, 0)))
        x, y, turn = x + c * length, y + s * length, turn + u(rng, -1.2, 1.2)
    mesh = merge(parts)
    centre = (mesh.bounds[0] + mesh.bounds[1]) / 2
    return ObjectModel("background", mesh.transformed(t=(-centre[0], -centre[1], 0.0)), [m])


def carton(rng) -> ObjectModel:
    W, D, H = u(rng, 0.15, 0.5), u(rng, 0.15, 0.45), u(rng, 0.1, 0.4)
    m = mat.make(rng, mat.pick(rng, CARDBOARD), "noise", 0.1, (0.02, 0.05))
    tape = mat.make(rng, (0.75, 0.65, 0.45), amount=0.03)
    return ObjectModel("background", merge([box((W, D, H), (0, 0, H / 2), 0), box((W + 0.002, 0.05, 0.002), (0, 0, H + 0.001), 1)]),
                       [m, tape])


def bag(rng) -> ObjectModel:
    W, D, H = u(rng, 0.3, 0.45), u(rng, 0.12, 0.22), u(rng, 0.3, 0.45)
    m = mat.make(rng, mat.pick(rng, DARK + CARDBOARD[:1]), "noise", 0.1, (0.01, 0.03))
    handle = box((0.02, 0.02, 0.12), (0, 0, H + 0.05), 0)
    return ObjectModel("background", merge([ellipsoid((W / 2, D / 2, H / 2), (0, 0, H / 2), material=0), handle]), [m])


def odd(rng) -> ObjectModel:
    """A small thing of no class of ours: a tin, a tub, a folder, a toy."""
    m = mat.make(rng, mat.pick(rng, ODDS + CARDBOARD), str(rng.choice(["plain", "noise", "stripes"])), 0.3, (0.01, 0.04))
    if rng.random() < 0.5:
        r, h = u(rng, 0.03, 0.07), u(rng, 0.04, 0.15)
        return ObjectModel("background", cylinder(r, h, (0, 0, h / 2), material=0), [m])
    W, D, H = u(rng, 0.05, 0.25), u(rng, 0.04, 0.2), u(rng, 0.03, 0.25)
    return ObjectModel("background", box((W, D, H), (0, 0, H / 2), 0), [m])


def add_clutter(room: Room, rng: np.random.Generator) -> int:
    """Clutter on the room's tables, counters and shelves, on its floor and against its walls;
    returns how many pieces were placed. Uses ``rng`` for every draw (the room's own stream is
    left where it was)."""
    own, room.rng = room.rng, rng
    try:
        placed = 0
        supports = [o for o in room.objects if o.surfaces and o.cls in ("table", "background")]
        for support in supports:
            for _ in range(int(rng.integers(2, 7))):
                kind = rng.choice(["paper", "paper", "cable", "odd", "odd", "carton"])
                model = {"paper": paper, "cable": cable, "odd": odd, "carton": carton}[str(kind)](rng)
                placed += room.on_surface(support, model, tags=("clutter",)) is not None
        for _ in range(int(rng.integers(1, 4))):
            placed += room.against_wall(carton(rng) if rng.random() < 0.5 else bag(rng), tags=("clutter",)) is not None
        for _ in range(int(rng.integers(0, 3))):
            placed += room.against_wall(cabinet(rng), tags=("clutter",)) is not None
        return placed
    finally:
        room.rng = own

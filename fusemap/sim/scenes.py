"""The five RVSU-style environments and their variations.

A scene is named ``environment:variation`` (``office:2``). Variations 1..5 of an environment
share its room type and furnishing plan but differ in the object set (optional items and
counts), the placements, the time of day (odd variations by day, even ones at night, unless a
caller overrides it) and the start pose. ``(scene, seed)`` fixes every random draw.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from fusemap.sim import objects as ob
from fusemap.sim.layout import WALLS, Placed, Room

ENVIRONMENTS = ("miniroom", "house", "apartment", "office", "company")
VARIATIONS = (1, 2, 3, 4, 5)
SPLITS = {"train": (1, 2, 3), "val": (4,), "test": (5,)}


@dataclass(frozen=True)
class SceneName:
    environment: str
    variation: int

    def __str__(self) -> str:
        return f"{self.environment}:{self.variation}"


def parse_scene(name: str) -> SceneName:
    """``office:2`` → SceneName; raises ValueError naming what is wrong."""
    env, sep, var = str(name).partition(":")
    if env not in ENVIRONMENTS:
        raise ValueError(f"unknown environment {env!r} in scene {name!r}; choose from {', '.join(ENVIRONMENTS)}")
    if not sep or not var.isdigit() or int(var) not in VARIATIONS:
        raise ValueError(f"scene {name!r} needs a variation 1..5, as in '{env}:2'")
    return SceneName(env, int(var))


def all_scenes(split: str | None = None) -> list[str]:
    variations = VARIATIONS if split is None else SPLITS[split]
    return [f"{e}:{v}" for e in ENVIRONMENTS for v in variations]


def scene_rng(scene: SceneName, seed: int, stream: str = "layout") -> np.random.Generator:
    """A generator fixed by (scene, seed, stream); independent streams for layout, noise, ..."""
    key = [ENVIRONMENTS.index(scene.environment), scene.variation, int(seed), zlib.crc32(stream.encode())]
    return np.random.default_rng(np.random.SeedSequence(key))


# room size ranges (width x, depth y), height, corridor margin (distance from wall to camera path)
ROOMS = {
    "miniroom": ((5.0, 5.6), (4.6, 5.0), 2.5, 1.7),
    "house": ((8.0, 9.0), (6.8, 7.6), 2.6, 1.8),
    "apartment": ((7.5, 8.5), (6.2, 7.0), 2.6, 1.75),
    "office": ((10.0, 11.0), (8.0, 9.0), 2.8, 1.8),
    "company": ((12.5, 13.5), (9.0, 10.0), 3.0, 1.9),
}


def new_room(scene: SceneName, rng: np.random.Generator) -> Room:
    (wr, dr, h, margin) = ROOMS[scene.environment]
    return Room(float(rng.uniform(*wr)), float(rng.uniform(*dr)), h, rng, margin)


# --- furnishing helpers --------------------------------------------------------------------------

def _maybe(rng, p: float) -> bool:
    return bool(rng.random() < p)


def _table_top(room: Room, support: Placed | None, classes, rng, cluster: bool = False):
    """Small objects on a support; with ``cluster`` the later ones stand right next to the first."""
    if support is None:
        return []
    placed = []
    for cls in classes:
        model = ob.BUILDERS[cls](rng)
        near = placed[-1] if (cluster and placed) else None
        p = room.on_surface(support, model, near=near, tags=("cluster",) if near is not None else ())
        if p is None and near is not None:
            p = room.on_surface(support, model)
        if p is not None:
            placed.append(p)
    return placed


def _fruit_bowl(room, support, rng):
    fruit = [str(rng.choice(["banana", "apple", "orange"])) for _ in range(int(rng.integers(2, 4)))]
    return _table_top(room, support, fruit, rng, cluster=True)


def _bookshelf(room: Room, rng, wall=None):
    s = room.against_wall(ob.shelf(rng), wall)
    if s is not None:
        for _ in range(int(rng.integers(2, 6))):
            room.on_surface(s, ob.book(rng, standing=_maybe(rng, 0.6)), yaw=0.0 if _maybe(rng, 0.5) else None)
        if _maybe(rng, 0.5):
            room.on_surface(s, ob.BUILDERS[str(rng.choice(["clock", "potted plant", "bowl", "cup"]))](rng))
    return s


def _wall_tv(room: Room, rng):
    # the paper's hard case: a TV mounted well above the floor, far from any support
    return room.on_wall(ob.tv(rng, mounted=True), float(rng.uniform(1.2, 1.55)), tags=("hard:wall_tv",))


def _wall_clock(room: Room, rng):
    return room.on_wall(ob.clock(rng), float(rng.uniform(1.7, 2.0)))


def _desk(room: Room, rng, wall=None, setup: str = "laptop"):
    d = room.against_wall(ob.table(rng, "desk"), wall)
    if d is None:
        return None
    if setup == "monitor":
        _table_top(room, d, ["tv", "keyboard", "mouse"], rng)
    else:
        _table_top(room, d, ["laptop", "mouse"], rng)
    _table_top(room, d, [c for c in ("cup", "cell phone", "book", "bottle") if _maybe(rng, 0.55)], rng)
    chair = ob.chair(rng)
    lo, hi = d.bounds
    wall_name = next(t.split(":")[1] for t in d.tags if t.startswith("wall:"))
    # a chair tucked under the desk: the objects-under-tables case
    cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
    depth = chair.size[1]
    xy = {"north": (cx, lo[1] - depth / 2 + 0.18), "south": (cx, hi[1] + depth / 2 - 0.18),
          "east": (lo[0] - depth / 2 + 0.18, cy), "west": (hi[0] + depth / 2 - 0.18, cy)}[wall_name]
    yaw = {"north": np.pi, "south": 0.0, "east": np.pi / 2, "west": -np.pi / 2}[wall_name]
    room.tucked(chair, xy, yaw, d)
    return d


def _kitchen(room: Room, rng, wall: str, length: float, appliances=("sink", "oven")):
    c = room.against_wall(ob.counter(rng, length), wall)
    if c is None:
        return None
    for a in appliances:
        room.against_wall(ob.BUILDERS[a](rng), wall)
    _table_top(room, c, [x for x in ("microwave", "toaster", "bottle", "knife", "cup", "bowl", "wine glass")
                         if _maybe(rng, 0.6)], rng)
    _fruit_bowl(room, c, rng)
    return c


def _dining(room: Room, rng, kind: str = "dining", n_chairs=(2, 6), xy=(0.0, 0.0), tuck: float = 0.12):
    chairs = [ob.chair(rng) for _ in range(int(rng.integers(n_chairs[0], n_chairs[1] + 1)))]
    t = room.table_group(ob.table(rng, kind), chairs, xy, yaw=0.0, tuck=tuck,
                         tags=("hard:large_table",) if kind in ("conference", "boardroom") else ())
    return t


def _people(room: Room, rng, n):
    for _ in range(n):
        room.free_floor(ob.person(rng), "any")


def _plants(room: Room, rng, n):
    for _ in range(n):
        p = room.against_wall(ob.potted_plant(rng))
        if p is None:
            room.free_floor(ob.potted_plant(rng))


# --- the five environments ----------------------------------------------------------------------

def furnish_miniroom(room: Room, rng):
    walls = list(rng.permutation(WALLS))
    room.against_wall(ob.bed(rng, (0.9, 1.1), sideways=True), walls[0]) or room.against_wall(ob.bed(rng, (0.9, 1.1), sideways=True))
    _desk(room, rng, walls[1], setup=str(rng.choice(["laptop", "monitor"])))
    _bookshelf(room, rng, walls[2])
    if _maybe(rng, 0.7):
        side = room.against_wall(ob.table(rng, "side"))
        _table_top(room, side, [c for c in ("bottle", "apple", "orange", "cup", "cell phone") if _maybe(rng, 0.5)], rng, cluster=True)
    if _maybe(rng, 0.5):
        room.against_wall(ob.couch(rng), walls[3])
    _wall_tv(room, rng)
    _wall_clock(room, rng)
    _plants(room, rng, int(rng.integers(1, 3)))


def furnish_house(room: Room, rng):
    walls = list(rng.permutation(WALLS))
    _kitchen(room, rng, walls[0], float(rng.uniform(1.8, 2.6)), ("sink", "oven", "refrigerator"))
    room.against_wall(ob.couch(rng), walls[1])
    side = room.against_wall(ob.table(rng, "side"), walls[1])
    _table_top(room, side, ["book", "cell phone"], rng)
    t = _dining(room, rng, "dining", (3, 6))
    _table_top(room, t, [c for c in ("cake", "bowl", "fork", "spoon", "knife", "wine glass", "cup", "bottle") if _maybe(rng, 0.6)], rng)
    _fruit_bowl(room, t, rng)
    if t is not None and _maybe(rng, 0.8):
        room.under(t, ob.BUILDERS[str(rng.choice(["book", "bottle", "bowl"]))](rng), tags=("hard:under_table",))
    _wall_tv(room, rng)
    _wall_clock(room, rng)
    _bookshelf(room, rng, walls[2])
    _plants(room, rng, int(rng.integers(1, 4)))
    _people(room, rng, int(rng.integers(0, 2)))


def furnish_apartment(room: Room, rng):
    walls = list(rng.permutation(WALLS))
    room.against_wall(ob.bed(rng, (0.9, 1.2), sideways=True), walls[0]) or room.against_wall(ob.bed(rng, (0.9, 1.2), sideways=True))
    _kitchen(room, rng, walls[1], float(rng.uniform(1.4, 2.0)), ("oven", "refrigerator"))
    # the bathroom corner
    room.against_wall(ob.toilet(rng), walls[2])
    room.against_wall(ob.sink(rng), walls[2])
    room.against_wall(ob.couch(rng), walls[3])
    t = _dining(room, rng, "dining", (2, 4))
    _table_top(room, t, [c for c in ("cup", "bowl", "spoon", "fork", "cake", "bottle", "laptop") if _maybe(rng, 0.5)], rng)
    if t is not None:
        room.under(t, ob.BUILDERS[str(rng.choice(["book", "bottle"]))](rng), tags=("hard:under_table",))
    _wall_tv(room, rng)
    if _maybe(rng, 0.7):
        _wall_clock(room, rng)
    _bookshelf(room, rng)
    _plants(room, rng, int(rng.integers(1, 3)))
    _people(room, rng, int(rng.integers(0, 2)))


def furnish_office(room: Room, rng):
    walls = list(rng.permutation(WALLS))
    t = _dining(room, rng, "conference", (6, 10), tuck=0.15)
    _table_top(room, t, [c for c in ("laptop", "laptop", "cup", "cup", "bottle", "cell phone", "book", "keyboard", "mouse")
                         if _maybe(rng, 0.6)], rng)
    _table_top(room, t, ["cup", "bottle", "cell phone"][: int(rng.integers(2, 4))], rng, cluster=True)
    for w in walls[:2]:
        for _ in range(int(rng.integers(1, 3))):
            _desk(room, rng, w, setup=str(rng.choice(["laptop", "monitor"])))
    k = room.against_wall(ob.counter(rng, float(rng.uniform(1.2, 1.8))), walls[2])
    room.against_wall(ob.refrigerator(rng), walls[2])
    _table_top(room, k, ["microwave", "cup", "bottle"][: int(rng.integers(1, 4))], rng)
    _wall_tv(room, rng)
    _wall_clock(room, rng)
    _bookshelf(room, rng, walls[3])
    _plants(room, rng, int(rng.integers(2, 4)))
    _people(room, rng, int(rng.integers(1, 3)))


def furnish_company(room: Room, rng):
    walls = list(rng.permutation(WALLS))
    t = _dining(room, rng, "boardroom", (8, 12), tuck=0.15)
    _table_top(room, t, [c for c in ("laptop", "laptop", "laptop", "cup", "cup", "bottle", "bottle", "cell phone", "book",
                                     "keyboard", "mouse", "wine glass") if _maybe(rng, 0.6)], rng)
    _table_top(room, t, ["cup", "cup", "bottle"], rng, cluster=True)
    for _ in range(int(rng.integers(2, 4))):
        _desk(room, rng, walls[0], setup=str(rng.choice(["laptop", "monitor"])))
    room.against_wall(ob.couch(rng), walls[1])
    room.against_wall(ob.couch(rng), walls[1])
    side = room.against_wall(ob.table(rng, "coffee"), walls[1])
    _table_top(room, side, ["book", "cup", "potted plant"][: int(rng.integers(1, 4))], rng)
    _kitchen(room, rng, walls[2], float(rng.uniform(1.6, 2.4)), ("sink", "refrigerator", "oven"))
    _wall_tv(room, rng)
    _wall_tv(room, rng)
    _wall_clock(room, rng)
    _bookshelf(room, rng, walls[3])
    _plants(room, rng, int(rng.integers(2, 5)))
    _people(room, rng, int(rng.integers(1, 4)))


FURNISH = {"miniroom": furnish_miniroom, "house": furnish_house, "apartment": furnish_apartment,
           "office": furnish_office, "company": furnish_company}

"""The maps' SQLite store: a map saved a frame at a time loads back exactly as it was (merges,
removals, poses let go and whose points make a box included), a save writes the rows of the objects that changed and no
others, a damaged row or database is reported and skipped, and delete drops a job's rows."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from fusemap.mapping import MapperSettings, ObjectMap
from fusemap.mapping.store import MapStore
from fusemap.types import Cuboids
from tests.unit.mapping.test_evidence import T_LOOK_X, detection, face, view


def state(m: ObjectMap) -> dict:
    d = m.to_dict()
    d["poses"] = dict(sorted(d["poses"].items(), key=lambda kv: int(kv[0])))
    return d


def stream(m: ObjectMap, frames: int, rng, store: MapStore | None = None) -> list:
    """A few objects seen in pieces (a table's two halves), jittered, and a one-off a frame that
    the next frames see no more (removed), with views and poses, every other frame's fusion
    selecting proposals (the chair's 3D detections unconfirmed there); saved each frame when ``store``."""
    table_l, table_r = face([0, -0.6, 0.75], [0.0, 0.2, 0.75]), face([0, 0.0, 0.75], [0.0, 0.8, 0.75])
    chair, cup = face([0.5, -1.0, 0.0], [0.5, -0.6, 0.9]), face([-1.5, -0.05, 0.45], [-1.5, 0.05, 0.55], 4)
    chair_bled = face([0.5, -1.3, 0.0], [0.5, -0.6, 0.9])      # a 2D mask that ran on (the size rule keeps it out of the box)
    removed = []
    for seq in range(frames):
        seen = (chair_bled, "2d") if seq % 2 else (chair, "3d")
        parts = [detection(seen[0] + rng.normal(0, 0.01, seen[0].shape), "chair", branch=seen[1]),
                 detection((table_l if seq % 2 else table_r) + rng.normal(0, 0.01, table_l.shape), "table")]
        if seq % 3 == 0:
            parts.append(detection(cup, "cup"))
        if seq % 4 == 1:                                     # a spurious box somewhere in view, once
            parts.append(detection(face([rng.uniform(-2, 1), rng.uniform(-1, 1), 0.3], [rng.uniform(-2, 1), 1.2, 0.6], 5),
                                   "bed", 0.5))
        change = m.integrate(seq, Cuboids.cat(parts), pose=T_LOOK_X, view=view(), selected=seq % 2 == 0)
        removed += change.removed
        if store is not None:
            store.save(m)
    return removed


def test_a_map_saved_frame_by_frame_loads_back_exactly(tmp_path):
    store = MapStore(tmp_path / MapStore.FILE)
    m = ObjectMap("job1", settings=MapperSettings(poses=10))          # poses let go past 10
    removed = stream(m, 40, np.random.default_rng(0), store)
    assert removed and len(m.objects) >= 2 and any(o.unconfirmed for o in m.objects.values())
    store.close()
    maps, problems = MapStore(tmp_path / MapStore.FILE).load_all(MapperSettings(poses=10))
    assert problems == [] and list(maps) == ["job1"]
    assert state(maps["job1"]) == state(m)
    assert maps["job1"].object_map() == m.object_map()
    assert len(maps["job1"].poses) == 10 and maps["job1"].changes() == set()

    again = MapStore(tmp_path / MapStore.FILE)                       # finishing after a restart
    back = again.load_all(MapperSettings(poses=10))[0]["job1"]
    gone = back.finish()
    again.save(back)
    assert gone and again.load_all(MapperSettings(poses=10))[0]["job1"].to_dict()["complete"]
    assert state(again.load_all(MapperSettings(poses=10))[0]["job1"]) == state(back)
    again.close()


def test_a_save_writes_only_the_objects_that_changed(tmp_path):
    m = ObjectMap("big")
    boxes = [face([x, y, 0.0], [x, y + 0.4, 0.6], 6) for x in range(10) for y in range(0, 40, 2)]
    for seq in range(0, len(boxes), 25):                  # 200 distinct objects, no views
        m.integrate(seq, Cuboids.cat([detection(b, "chair") for b in boxes[seq:seq + 25]]))
    assert len(m.objects) == 200
    store = MapStore(tmp_path / MapStore.FILE)
    assert store.save(m) == 200                           # a map the store has not seen: whole
    assert store.save(m) == 0                             # nothing changed: the metadata row only
    before = store.db.total_changes
    m.integrate(1000, Cuboids.cat([detection(boxes[k], "chair") for k in (3, 50, 170)]))
    assert m.changes() == {4, 51, 171}
    assert store.save(m) == 3
    assert store.db.total_changes - before == 3 + 2       # 3 object rows, the metadata row, the frame's row
    assert m.changes() == set()
    store.close()
    assert state(MapStore(tmp_path / MapStore.FILE).load_all()[0]["big"]) == state(m)


def test_a_damaged_row_is_skipped_and_reported(tmp_path):
    store = MapStore(tmp_path / MapStore.FILE)
    for job in ("a", "b"):
        m = ObjectMap(job)
        stream(m, 6, np.random.default_rng(1))
        store.save(m)
    ids = sorted(m.objects)
    store.close()
    db = sqlite3.connect(tmp_path / MapStore.FILE)
    db.execute("UPDATE objects SET record = ? WHERE job = 'b' AND id = ?", (b"\x00broken", ids[0]))
    db.execute("INSERT INTO maps VALUES ('c', '{not json')")
    db.commit()
    db.close()
    maps, problems = MapStore(tmp_path / MapStore.FILE).load_all()
    assert sorted(maps) == ["a", "b"]
    assert sorted(maps["b"].objects) == ids[1:]
    assert {(p.job, p.object_id) for p in problems} == {("b", ids[0]), ("c", None)}


def test_a_damaged_database_is_set_aside(tmp_path):
    path = tmp_path / MapStore.FILE
    path.write_bytes(b"this is not a database" * 100)
    seen = []
    store = MapStore.open(path, on_damaged=lambda aside, e: seen.append(aside))
    assert store.load_all() == ({}, [])
    (aside,) = seen
    assert aside.read_bytes().startswith(b"this is not") and aside.name.startswith(MapStore.FILE + ".damaged-")
    store.close()


def test_delete_drops_every_row_of_the_job(tmp_path):
    store = MapStore(tmp_path / MapStore.FILE)
    for job in ("a", "b"):
        m = ObjectMap(job)
        stream(m, 4, np.random.default_rng(2))
        store.save(m)
    store.delete("a")
    assert store.jobs() == ["b"]
    for table in ("maps", "objects", "frames"):
        assert store.db.execute(f"SELECT count(*) FROM {table} WHERE job = 'a'").fetchone()[0] == 0
    m.integrate(99, Cuboids.empty())                      # b goes on saving incrementally
    store.save(m)
    store.close()
    assert state(MapStore(tmp_path / MapStore.FILE).load_all()[0]["b"]) == state(m)


def test_a_newer_schema_is_refused(tmp_path):
    MapStore(tmp_path / MapStore.FILE).close()
    db = sqlite3.connect(tmp_path / MapStore.FILE)
    db.execute("PRAGMA user_version = 99")
    db.commit()
    db.close()
    with pytest.raises(RuntimeError, match="newer FuseMap"):
        MapStore.open(tmp_path / MapStore.FILE)

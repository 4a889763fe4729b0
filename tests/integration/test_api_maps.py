"""A job's map as the API gives it: a mapper's snapshot through ``wire.map_objects``, the one
top-label rule (background never tops), the class / region / min_probability filters."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusemap.runtime.wire import map_objects
from fusemap.types import CLASS_LIST
from proto import MapObject, MapSnapshot
from services.api.errors import BadRequest
from services.api.routes.maps import parse_class, parse_region, select
from services.api.maps import JobMap
from services.api.schemas import MapObjectList, map_object_content, map_object_list, object_map

C = len(CLASS_LIST)
CHAIR, TABLE, BACKGROUND = CLASS_LIST.index("chair"), CLASS_LIST.index("table"), CLASS_LIST.index("background")


def probs(**by_index) -> np.ndarray:
    p = np.full(C, 0.01, np.float32)
    for i, v in by_index.items():
        p[int(i[1:])] = v
    return (p / p.sum()).astype(np.float32)


@pytest.fixture
def job_map() -> JobMap:
    objects = [
        MapObject(7, np.array([0.0, 0.0, 0.5]), np.array([0.5, 0.5, 1.0]), probs(**{f"i{CHAIR}": 0.8}), 5, 0, 9),
        MapObject(8, np.array([2.0, 1.0, 0.4]), np.array([1.2, 0.8, 0.8]), probs(**{f"i{TABLE}": 0.3}), 3, 2, 6),
        # background most probable: the object's class is its best other class
        MapObject(9, np.array([-1.0, 3.0, 0.2]), np.array([0.3, 0.3, 0.3]),
                  probs(**{f"i{BACKGROUND}": 0.9, f"i{CHAIR}": 0.05}), 2, 4, 4),
        # a tie: the lower class index wins
        MapObject(10, np.array([5.0, 5.0, 5.0]), np.array([0.1, 0.1, 0.1]),
                  probs(**{f"i{TABLE}": 0.4, f"i{CHAIR}": 0.4}), 2, 1, 8),
    ]
    snap = MapSnapshot.decode(MapSnapshot("j1", objects, frames=10, complete=True).encode())
    return JobMap(map_objects(snap), snap.frames, snap.complete)


def test_the_objects_json(job_map):
    doc = map_object_list(job_map, range(4)).model_dump(mode="json", by_alias=True)
    assert doc["count"] == 4 and doc["complete"] is True
    first = doc["objects"][0]
    assert list(first) == ["id", "class", "probability", "centroid", "extent", "observations", "first_seq",
                           "last_seq", "label_probs"]
    assert first["id"] == 7 and first["class"] == "chair" and first["centroid"] == [0.0, 0.0, 0.5]
    assert first["probability"] == pytest.approx(max(first["label_probs"]))
    assert [o["class"] for o in doc["objects"]] == ["chair", "table", "chair", CLASS_LIST[min(CHAIR, TABLE)]]
    assert (doc["objects"][1]["observations"], doc["objects"][1]["first_seq"], doc["objects"][1]["last_seq"]) == (3, 2, 6)
    json.dumps(doc, allow_nan=False)


def test_the_benchbot_object_map(job_map):
    doc = object_map(job_map).model_dump(mode="json")
    assert list(doc) == ["objects", "class_list", "complete", "frames", "stale"]
    assert doc["class_list"] == list(CLASS_LIST) and doc["frames"] == 10 and doc["stale"] is False
    assert list(doc["objects"][0]) == ["label_probs", "centroid", "extent"] and len(doc["objects"]) == 4


def test_filters(job_map):
    objs = job_map.objects
    assert select(objs, None, None, 0.0).tolist() == [0, 1, 2, 3]
    assert select(objs, "chair", None, 0.0).tolist() == [i for i in range(4) if objs.label_names[i] == "chair"]
    assert select(objs, "chair", None, 0.5).tolist() == [0]
    assert select(objs, None, None, 0.99).tolist() == []                # min_probability alone applies too
    assert select(objs, None, None, 0.6).tolist() == [0]
    assert select(objs, None, parse_region("-0.1,-0.1,0,0.1,0.1,1"), 0.0).tolist() == [0]
    assert select(objs, "table", parse_region("-9,-9,-9,9,9,9"), 0.0).tolist() == [1] + ([3] if TABLE < CHAIR else [])
    assert select(objs[[]], "chair", parse_region("0,0,0,1,1,1"), 0.0).tolist() == []


def test_filter_parameters():
    assert parse_class(None) is None and parse_class("Chair") == "chair"
    with pytest.raises(BadRequest) as e:
        parse_class("spaceship")
    assert (e.value.field, e.value.problem) == ("class", "unknown class 'spaceship'")
    assert parse_region(None) is None and parse_region("0,0,0,1,1,1").tolist() == [0, 0, 0, 1, 1, 1]
    for bad in ("1,2,3", "a,b,c,d,e,f", "2,0,0,1,1,1", ""):
        with pytest.raises(BadRequest) as e:
            parse_region(bad)
        assert e.value.field == "region"


def _reference_body(m: JobMap, rows, offset=0, limit=10000) -> bytes:
    """The body as the route wrote it before: a MapObjectItem model per object, dumped, json.dumps'd."""
    from services.api.schemas import MapObjectItem
    o, rows = m.objects, list(rows)
    page = rows[offset:offset + limit]
    names, probability = o.label_names, o.label_probabilities
    items = [MapObjectItem(id=int(o.ids[i]), class_=names[i], probability=float(probability[i]),
                           centroid=[float(x) for x in o.centroids[i]], extent=[float(x) for x in o.extents[i]],
                           observations=int(o.observations[i]), first_seq=int(o.first_seq[i]),
                           last_seq=int(o.last_seq[i]), label_probs=[float(x) for x in o.probs[i]]) for i in page]
    end = offset + len(items)
    doc = MapObjectList(objects=items, count=len(items), complete=m.complete, total=len(rows), offset=offset,
                        next_offset=end if end < len(rows) else None).model_dump(mode="json", by_alias=True)
    return json.dumps(doc, ensure_ascii=False, allow_nan=False, indent=None, separators=(",", ":")).encode()


def test_the_body_is_the_models_document_byte_for_byte(job_map):
    from services.api.routes.maps import json_body
    objs = job_map.objects
    for rows, offset, limit in [(range(4), 0, 10000), (select(objs, "chair", None, 0.0), 0, 10000), (range(4), 1, 2),
                                (range(4), 9, 5), ([], 0, 10)]:
        assert json_body(map_object_content(job_map, rows, offset, limit)) == _reference_body(job_map, rows, offset, limit)
        assert map_object_list(job_map, rows, offset, limit).model_dump(mode="json", by_alias=True) == \
            json.loads(_reference_body(job_map, rows, offset, limit))


def test_the_map_reader_decodes_a_snapshot_once_while_it_is_unchanged(bus_config, bus, tmp_path):
    """A real mapper on the test router, the job handed to it on its owner key: the reader asks it
    every time, decodes a snapshot once while the mapper answers the same bytes, and a new frame
    gives a new map; a job handed to no mapper has no map (nobody answers its key)."""
    from fusemap.runtime.bus import publish
    from proto import FusedDetections, keys
    from services.api.errors import MapUnavailable
    from services.api.maps import MapReader
    from services.mapper.main import MapperService
    from tests.owners import give
    from tests.waiting import wait_until

    def fused(seq: int) -> bytes:
        return FusedDetections("j1", seq, float(seq), "3d", np.array([[0.0, 0.0, 0.5]]), np.array([[0.5, 0.5, 1.0]]),
                               probs(**{f"i{CHAIR}": 0.8})[None], np.array([0.9], np.float32), ["3d"]).encode()

    mapper = MapperService(bus=bus_config, state_dir=tmp_path / "mapper", instance="m1")
    session = bus()
    reader = MapReader(session, query_timeout=5.0, kept_timeout=1.0)
    try:
        give(session, mapper, "j1", mode="3d")                             # handed over as the coordinator does
        publish(session, keys.fused("j1"), fused(0))
        first = wait_until(lambda: reader.map("j1") if "j1" in mapper.maps and mapper.maps["j1"].frames == 1 else None,
                           10, what="the mapper's map of j1 with frame 0")
        assert reader.map("j1") is first                                   # the same bytes: decoded once
        assert not first.objects.centroids.flags.writeable and first.frames == 1 and not first.complete
        publish(session, keys.fused("j1"), fused(1))
        changed = wait_until(lambda: (m := reader.map("j1")).frames == 2 and m, 10, what="frame 1 in the map")
        assert changed is not first and changed.bodies == {} and len(changed.objects) == 1
        with pytest.raises(MapUnavailable):
            reader.map("nope")                                             # handed to no mapper: nobody answers
    finally:
        reader.close()
        mapper.close()

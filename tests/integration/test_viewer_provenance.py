"""Where a map object came from and where the camera went, for the viewer: the map keeps the
frames and branches that observed each object (bounded) and the camera poses of its frames,
persists them (files without them still load), never lets them change the map's numbers; the
messages carry them as optional fields (older messages still decode); the mapper service serves
them on a real router when a query asks, and publishes them with its updates."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from fusemap.mapping import MapperSettings, ObjectMap
from fusemap.runtime.bus import payload_bytes, wait_for
from fusemap.runtime.wire import map_object_list, map_selector, provenance_of
from fusemap.types import Cuboids
from fusemap.types.classes import CLASS_IDS, CLASS_LIST
from proto import Control, FusedDetections, MapSnapshot, MapUpdate, ProtoError, keys
from proto.codec import decode, encode
from services.mapper.main import MapperService
from tests.owners import give

C = len(CLASS_LIST)


def onehot(cls, conf=0.8):
    p = np.full(C, (1 - conf) / (C - 1), np.float32)
    p[CLASS_IDS[cls]] = conf
    return p / p.sum()


def pose(seq: int) -> np.ndarray:
    """A camera pose: turned a little about z each frame, at robot height."""
    a = 0.1 * seq
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [0.5 * seq, -2.0, 1.2]
    return T


# chair seen by both branches, table by the 3D branch, a cup by the 2D branch; a low-score detection
SCENE = [("chair", (0.0, 0.0, 0.45), (0.5, 0.5, 0.9), "both", 0.9), ("table", (2.0, 0.0, 0.4), (1.2, 0.8, 0.8), "3d", 0.6),
         ("cup", (4.0, 0.0, 0.8), (0.1, 0.1, 0.12), "2d", 0.7), ("bed", (-3.0, 3.0, 0.3), (2.0, 1.5, 0.6), "3d", 0.01)]


def frame(seq: int, rows=SCENE, jitter=0.01) -> Cuboids:
    rng = np.random.default_rng(seq)
    c = np.array([r[1] for r in rows]) + rng.normal(0, jitter, (len(rows), 3))
    e = np.array([r[2] for r in rows])
    return Cuboids(c, e, np.array([onehot(r[0]) for r in rows]), np.array([r[4] for r in rows], np.float32),
                   np.array([r[3] for r in rows]))


def by_class(m: ObjectMap) -> dict[str, int]:
    s = m.snapshot()
    return dict(zip(s.label_names, s.ids.tolist()))


def test_objects_keep_their_frames_and_branches_and_the_map_its_trajectory():
    m = ObjectMap("j")
    for seq in (3, 0, 2, 1, 4):                                     # out of order, as frames arrive
        m.integrate(seq, frame(seq), pose=pose(seq))
    m.integrate(2, frame(2), pose=pose(9))                          # a repeated frame counts once
    ids = by_class(m)
    prov = m.provenance()
    assert prov[ids["chair"]] == {"sightings": [[q, "both"] for q in range(5)], "branch_counts": {"2d": 0, "3d": 0, "both": 5}}
    assert prov[ids["table"]]["branch_counts"] == {"2d": 0, "3d": 5, "both": 0}
    assert prov[ids["cup"]]["branch_counts"] == {"2d": 5, "3d": 0, "both": 0}
    assert "bed" not in ids                                         # under min_score: never an object
    seqs, poses = m.trajectory()
    assert seqs.tolist() == [0, 1, 2, 3, 4] and np.allclose(poses, [pose(q) for q in range(5)])
    assert np.allclose(m.pose(3), pose(3)) and m.pose(7) is None
    m.finish()                                                      # rebuilt in seq order: the same provenance
    ids = by_class(m)
    assert m.provenance()[ids["chair"]]["sightings"] == [[q, "both"] for q in range(5)]
    assert sum(m.provenance()[ids["table"]]["branch_counts"].values()) == m.objects[ids["table"]].observations == 5


def test_sightings_and_poses_are_bounded_and_merges_add_up():
    m = ObjectMap("j", settings=MapperSettings(sightings=4, poses=6))
    for seq in range(10):
        m.integrate(seq, frame(seq, SCENE[:1]), pose=pose(seq))
    (chair,) = m.provenance().values()
    assert chair["sightings"] == [[q, "both"] for q in (6, 7, 8, 9)] and chair["branch_counts"]["both"] == 10
    assert m.trajectory()[0].tolist() == [4, 5, 6, 7, 8, 9]
    # two overlapping chairs seen in the same frames merge: their counts add up
    two = ObjectMap("k", settings=MapperSettings(min_overlap=0.9))
    for seq in range(3):
        two.integrate(seq, frame(seq, [SCENE[0], ("chair", (0.12, 0.0, 0.45), (0.5, 0.5, 0.9), "3d", 0.8)], 0.0))
    two.finish()
    (merged,) = two.provenance().values()
    assert merged["branch_counts"] == {"2d": 0, "3d": 3, "both": 3}
    assert [q for q, _ in merged["sightings"]] == [0, 0, 1, 1, 2, 2]


def test_provenance_and_poses_never_change_the_maps_numbers():
    plain, rich = ObjectMap("a"), ObjectMap("b")
    for seq in range(6):
        f = frame(seq)
        plain.integrate(seq, Cuboids(f.centroids, f.extents, f.probs, f.scores))   # provenance defaults to 3d
        rich.integrate(seq, f, pose=pose(seq))
    assert rich.object_map() == plain.object_map()
    plain.finish(), rich.finish()
    assert rich.object_map() == plain.object_map()


def test_maps_persist_provenance_and_poses_and_old_files_still_load(tmp_path):
    m = ObjectMap("j")
    for seq in range(4):
        m.integrate(seq, frame(seq), pose=pose(seq))
    m.save(tmp_path / "j.json")
    again = ObjectMap.load(tmp_path / "j.json")
    assert again.provenance() == m.provenance() and np.allclose(again.trajectory()[1], m.trajectory()[1])
    # a file written before provenance was kept: no poses, no sightings
    old = copy.deepcopy(m.to_dict())
    del old["poses"]
    for o in old["objects"]:
        del o["sightings"], o["branch_counts"]
    legacy = ObjectMap.from_dict(old)
    assert legacy.object_map() == m.object_map() and len(legacy.trajectory()[0]) == 0
    assert all(p == {"sightings": [], "branch_counts": {"2d": 0, "3d": 0, "both": 0}} for p in legacy.provenance().values())
    legacy.finish(), m.finish()
    assert legacy.object_map() == m.object_map()                   # completes to the same numbers
    assert all(not p["sightings"] for p in legacy.provenance().values())      # nothing is made up


def test_messages_carry_pose_provenance_and_trajectory_as_optional_fields():
    f = frame(0)
    fused = FusedDetections("job-1", 7, 1.0, "fused+propsel", f.centroids, f.extents, f.probs, f.scores,
                            list(f.provenance), T_map_cam=pose(7))
    assert np.allclose(FusedDetections.decode(fused.encode()).T_map_cam, pose(7))
    body = decode(fused.encode()).body
    del body["T_map_cam"], body["schema"]
    assert FusedDetections.decode(encode(body)).T_map_cam is None   # an older fusion service's message
    bad = pose(7)
    bad[0, 0] = 3.0
    with pytest.raises(ProtoError, match="T_map_cam"):
        FusedDetections.decode(FusedDetections("job-1", 7, 1.0, "3d", f.centroids, f.extents, f.probs, f.scores,
                                               list(f.provenance), T_map_cam=bad).encode())

    m = ObjectMap("job-1")
    for seq in range(3):
        m.integrate(seq, frame(seq), pose=pose(seq))
    objs = map_object_list(m.snapshot(), m.provenance())
    snap = MapSnapshot("job-1", objs, m.frames, False)
    snap.trajectory_seqs, snap.trajectory = m.trajectory()
    back = MapSnapshot.decode(snap.encode())
    assert back.trajectory_seqs.tolist() == [0, 1, 2] and np.allclose(back.trajectory, [pose(q) for q in range(3)])
    by_id = {o.id: provenance_of(o) for o in back.objects}
    for oid, p in m.provenance().items():
        assert by_id[oid]["sightings"] == [{"seq": q, "branch": b} for q, b in p["sightings"]]
        assert by_id[oid]["branch_counts"] == p["branch_counts"] and by_id[oid]["frames"] == [0, 1, 2]
    plain = MapSnapshot.decode(MapSnapshot("job-1", map_object_list(m.snapshot()), 3, False).encode())
    assert plain.trajectory is None and all(o.sightings is None and provenance_of(o) is None for o in plain.objects)
    update = MapUpdate.decode(MapUpdate("job-1", 2, objs, [5], T_map_cam=pose(2)).encode())
    assert np.allclose(update.T_map_cam, pose(2)) and provenance_of(update.changed[0]) is not None
    assert MapUpdate.decode(MapUpdate("job-1", 2, objs, [5]).encode()).T_map_cam is None
    body = decode(snap.encode()).body
    body["sightings"]["data"] = np.full(len(body["sightings"]["data"]) // 8, 9, np.int64).tobytes()
    del body["schema"]
    with pytest.raises(ProtoError, match="sightings"):
        MapSnapshot.decode(encode(body))
    with pytest.raises(ValueError):
        map_selector("job-1", "everything")


def _fused(job, seq, rows=SCENE):
    f = frame(seq, rows)
    return FusedDetections(job, seq, float(seq), "fused+propsel", f.centroids, f.extents, f.probs, f.scores,
                           list(f.provenance), T_map_cam=pose(seq)).encode()


def _snapshot(session, selector):
    """The snapshot, asked again until the mapper's queryable is reachable (a mapper just
    started declares it through the router: a query before that finds nobody to answer)."""
    got = []
    assert wait_for(lambda: got.append(list(session.get(selector, timeout=5))) or len(got[-1]) > 0, 20), selector
    (reply,) = got[-1]
    return MapSnapshot.decode(payload_bytes(reply.ok))


def test_the_mapper_serves_provenance_and_the_trajectory_and_publishes_poses(bus_config, bus, tmp_path):
    mapper = MapperService(state_dir=tmp_path, mapper_grace=5, bus=bus_config, instance="m1")
    client = bus()
    updates = []
    client.declare_subscriber(keys.map_updates("j1"), lambda s: updates.append(MapUpdate.decode(payload_bytes(s))))
    try:
        give(client, mapper, "j1")                           # handed over as the coordinator does
        for seq in range(4):
            client.put(keys.fused("j1"), _fused("j1", seq))
        assert wait_for(lambda: mapper.metrics.get("frames_integrated_total") == 4 and len(updates) >= 4, 10)
        plain = _snapshot(client, keys.map_("j1"))
        assert plain.trajectory is None and all(o.sightings is None for o in plain.objects)
        rich = _snapshot(client, map_selector("j1", "provenance", "trajectory"))
        assert rich.trajectory_seqs.tolist() == [0, 1, 2, 3] and np.allclose(rich.trajectory[2], pose(2))
        counts = {CLASS_LIST[int(np.argmax(o.probs))]: provenance_of(o)["branch_counts"] for o in rich.objects}
        assert counts == {"chair": {"2d": 0, "3d": 0, "both": 4}, "table": {"2d": 0, "3d": 4, "both": 0},
                          "cup": {"2d": 4, "3d": 0, "both": 0}}
        only = _snapshot(client, map_selector("j1", "trajectory"))
        assert only.trajectory is not None and all(o.sightings is None for o in only.objects)
        u = next(u for u in updates if u.seq == 3)
        assert np.allclose(u.T_map_cam, pose(3)) and all(provenance_of(o) is not None for o in u.changed)
        client.put(keys.lifecycle("j1"), Control("j1", "end-of-stream", frames=4).encode())
        assert wait_for(lambda: _snapshot(client, keys.map_("j1")).complete, 10)
        final = updates[-1]
        # fused+propsel: no 2D proposal ever confirmed the table, so the completed map drops it
        table = next(o.id for o in rich.objects if CLASS_LIST[int(np.argmax(o.probs))] == "table")
        assert {o.id for o in final.changed} == {o.id for o in rich.objects} - {table} and table in final.removed
        assert all(sum(provenance_of(o)["branch_counts"].values()) == o.observations == 4 for o in final.changed)
    finally:
        mapper.close()
    restarted = MapperService(state_dir=tmp_path, mapper_grace=5, bus=bus_config, instance="m2")
    try:
        again = _snapshot(client, map_selector("j1", "provenance", "trajectory"))
        assert again.complete and again.trajectory_seqs.tolist() == [0, 1, 2, 3]
        assert {o.id: provenance_of(o) for o in again.objects} == {o.id: provenance_of(o) for o in final.changed}
    finally:
        restarted.close()

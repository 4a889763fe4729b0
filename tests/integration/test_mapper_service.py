"""The mapper service on a real zenoh router: maps built from fused messages, served as a
queryable, updates published, end of stream, persistence across a restart, bad messages. Each
job is handed to the mapper on its owner key as the coordinator does (:func:`tests.owners.give`);
it is dropped there too (``delete``: :func:`tests.owners.tell`)."""

from __future__ import annotations

import numpy as np

from fusemap.runtime.bus import payload_bytes, wait_for
from fusemap.types.classes import CLASS_IDS, CLASS_LIST
from tests.conftest import view_of
from tests.owners import give, tell
from proto import Control, ErrorReply, FusedDetections, MapSnapshot, MapUpdate, keys
from services.mapper.main import MapperService

C = len(CLASS_LIST)


def _fused(job, seq, cls="chair", at=(0.0, 0.0, 0.45), branch="both", mode="fused+propsel", late=()):
    p = np.full((1, C), 0.2 / (C - 1), np.float32)
    p[0, CLASS_IDS[cls]] = 0.8
    p /= p.sum(axis=1, keepdims=True)
    return FusedDetections(job, seq, float(seq), mode, np.array([at]), np.array([[0.5, 0.5, 0.9]]), p,
                           np.array([0.9], np.float32), [branch], late=list(late)).encode()


def _snapshot(session, job):
    """The map of ``job`` as the mapper answers it. A mapper that has just started is asked again
    until the router has learned its queryable (a query sent before that reaches nobody)."""
    replies = []
    assert wait_for(lambda: replies.extend(session.get(keys.map_(job), timeout=5)) or replies, 10)
    assert len(replies) == 1
    r = replies[0]
    if r.ok is None:
        return ErrorReply.decode(payload_bytes(r.err))
    return MapSnapshot.decode(payload_bytes(r.ok))


def test_mapper_builds_serves_persists_and_survives_bad_messages(bus_config, bus, tmp_path):
    cfg = bus_config
    mapper = MapperService(state_dir=tmp_path, mapper_grace=5, bus=cfg, instance="m1")
    client = bus()
    updates = []
    client.declare_subscriber(keys.map_updates("job1"), lambda s: updates.append(MapUpdate.decode(payload_bytes(s))))
    try:
        give(client, mapper, "job1")                                            # the job is handed over
        client.put(keys.fused("job1"), b"\x00garbage")                          # malformed: skipped
        for seq in range(3):
            client.put(keys.fused("job1"), _fused("job1", seq))
        client.put(keys.fused("job1"), _fused("job1", 1))                       # a duplicate frame
        client.put(keys.fused("job1"), _fused("job1", 3, "toilet", at=(3.0, 0.0, 0.4)))   # seen once
        empty = FusedDetections("job1", 4, 4.0, "3d", np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, C), np.float32),
                                np.zeros(0, np.float32), [], **view_of((3.0, 0.0, 0.4)))   # saw the toilet's place
        client.put(keys.fused("job1"), empty.encode())                          # a frame with nothing in it
        assert wait_for(lambda: mapper.metrics.get("frames_integrated_total") == 5, 10)
        assert mapper.metrics.get("bad_messages_total", key="fused") == 1
        assert mapper.metrics.get("duplicate_frames_total") == 1                # seq 1 again: ignored
        snap = _snapshot(client, "job1")
        assert snap.frames == 5 and not snap.complete and len(snap.objects) == 2
        assert snap.missing is None                                             # no end-of-stream yet
        client.put(keys.lifecycle("job1"), Control("job1", "end-of-stream", frames=5).encode())
        assert wait_for(lambda: _snapshot(client, "job1").complete, 10)
        snap = _snapshot(client, "job1")
        assert snap.missing.tolist() == []
        (chair,) = snap.objects                                                 # the one-off toilet is pruned
        assert CLASS_LIST[int(np.argmax(chair.probs))] == "chair" and chair.observations == 3
        assert any(u.removed for u in updates) and len(updates) >= 5
        assert list(client.get(keys.map_("nojob"), timeout=2)) == []           # a job not handed to it: unanswered
    finally:
        mapper.close()
    restarted = MapperService(state_dir=tmp_path, mapper_grace=5, bus=cfg, instance="m2")
    try:
        again = _snapshot(client, "job1")
        assert again.complete and [o.id for o in again.objects] == [chair.id] and again.missing.tolist() == []
        assert np.allclose(again.objects[0].centroid, chair.centroid)
    finally:
        restarted.close()


def test_a_restarted_mapper_moves_old_json_maps_in_and_skips_damaged_rows(bus_config, bus, tmp_path, caplog):
    import sqlite3

    from fusemap.mapping import ObjectMap
    from fusemap.mapping.store import MapStore
    from fusemap.runtime.wire import cuboids_from_message

    old = ObjectMap("old1", CLASS_LIST)                                        # a map a mapper before the database saved
    for seq in range(3):
        old.integrate(seq, cuboids_from_message(FusedDetections.decode(_fused("old1", seq))))
    old.save(tmp_path / "old1.json")
    (tmp_path / "broken.json").write_text("{not json")
    client = bus()
    mapper = MapperService(state_dir=tmp_path, mapper_grace=5, bus=bus_config, instance="m1")
    try:
        assert not (tmp_path / "old1.json").exists() and (tmp_path / "broken.json").exists()
        assert sorted(mapper.maps) == ["old1"]
        assert [o.id for o in _snapshot(client, "old1").objects] == sorted(old.objects)
        for job in ("job2", "job3"):
            give(client, mapper, job)
            for seq in range(4):
                client.put(keys.fused(job), _fused(job, seq, at=(0.0, 0.0, 0.45)))
                client.put(keys.fused(job), _fused(job, seq, "table", at=(3.0, 0.0, 0.4)))   # the same seq: ignored
        assert wait_for(lambda: mapper.metrics.get("frames_integrated_total") == 8, 10)
        assert wait_for(lambda: mapper.metrics.get("duplicate_frames_total") == 8, 10)
        kept = {j: _snapshot(client, j) for j in ("old1", "job2", "job3")}
    finally:
        mapper.close()                                                          # saves what changed since the last save
    db = sqlite3.connect(tmp_path / MapStore.FILE)
    (gone,) = db.execute("SELECT min(id) FROM objects WHERE job = 'job3'").fetchone()
    db.execute("UPDATE objects SET record = x'00' WHERE job = 'job3' AND id = ?", (gone,))
    db.commit()
    db.close()
    restarted = MapperService(state_dir=tmp_path, mapper_grace=5, bus=bus_config, instance="m2")
    try:
        assert sorted(restarted.maps) == ["job2", "job3", "old1"]
        for job in ("old1", "job2"):
            again = _snapshot(client, job)
            assert [(o.id, o.observations) for o in again.objects] == [(o.id, o.observations) for o in kept[job].objects]
            assert np.allclose([o.centroid for o in again.objects], [o.centroid for o in kept[job].objects])
            assert again.frames == kept[job].frames
        assert [o.id for o in _snapshot(client, "job3").objects] == [o.id for o in kept["job3"].objects if o.id != gone]
        assert "could not load map object" in caplog.text and "could not load map" in caplog.text
        tell(client, restarted, "job2", "delete")                                # dropped: confirmed once done
        assert "job2" not in restarted.maps and not restarted.job_keys.has("job2")
        assert restarted.store.jobs() == ["job3", "old1"]
    finally:
        restarted.close()


def test_the_map_query_answers_the_kept_snapshot_until_the_map_changes(bus_config, bus, tmp_path):
    mapper = MapperService(state_dir=tmp_path, mapper_grace=5, bus=bus_config, instance="m-kept")
    client = bus()
    try:
        give(client, mapper, "jobk")
        client.put(keys.fused("jobk"), _fused("jobk", 0))
        assert wait_for(lambda: mapper.metrics.get("frames_integrated_total") == 1, 10)

        def raw(selector):
            (r,) = list(client.get(selector, timeout=5))
            return payload_bytes(r.ok)

        first = raw(keys.map_("jobk"))
        assert raw(keys.map_("jobk")) == first and MapSnapshot.decode(first).frames == 1
        rich = MapSnapshot.decode(raw(keys.map_("jobk") + "?provenance;trajectory"))
        assert rich.objects[0].sightings is not None and rich.trajectory is not None
        assert raw(keys.map_("jobk")) == first                  # the options are kept apart
        client.put(keys.fused("jobk"), _fused("jobk", 1))
        assert wait_for(lambda: mapper.metrics.get("frames_integrated_total") == 2, 10)
        later = MapSnapshot.decode(raw(keys.map_("jobk")))
        assert later.frames == 2 and later.objects[0].observations == 2
        client.put(keys.lifecycle("jobk"), Control("jobk", "end-of-stream", frames=2).encode())
        assert wait_for(lambda: MapSnapshot.decode(raw(keys.map_("jobk"))).complete, 10)
        tell(client, mapper, "jobk", "delete")                 # dropped: its map no longer answered
        assert list(client.get(keys.map_("jobk"), timeout=2)) == []
        assert "jobk" not in mapper._answers                   # nor its kept snapshots held
    finally:
        mapper.close()


def test_under_proposal_selection_the_map_drops_what_no_2d_proposal_ever_confirmed(bus_config, bus, tmp_path):
    # three frames of a 3D proposal alone: dropped at the end when the 2D branch saw those
    # frames (fused+propsel); kept when it was late for them or the mode selects nothing
    mapper = MapperService(state_dir=tmp_path, mapper_grace=5, bus=bus_config, instance="m1")
    client = bus()
    jobs = {"seen": {}, "late": {"late": ["detector2d"]}, "fused": {"mode": "fused"}}
    try:
        for job, how in jobs.items():
            give(client, mapper, job, mode=how.get("mode", "fused+propsel"))
            for seq in range(3):
                client.put(keys.fused(job), _fused(job, seq, "table", branch="3d", **how))
            client.put(keys.lifecycle(job), Control(job, "end-of-stream", frames=3).encode())
        for job in jobs:
            assert wait_for(lambda: _snapshot(client, job).complete, 10)
        assert [len(_snapshot(client, job).objects) for job in jobs] == [0, 1, 1]
    finally:
        mapper.close()


def test_instances_with_a_folder_each_take_over_the_single_mappers_database(bus_config, bus, tmp_path):
    """A mapper from before the instances kept a folder each saved its maps in the shared folder;
    with ``FUSEMAP_STATE_DIR`` ``<folder>/{instance}``, the first instance to start moves that
    database into its own folder and serves its maps; the next starts empty; nothing is left behind."""
    from fusemap.mapping.store import MapStore

    client = bus()
    single = MapperService(state_dir=tmp_path, mapper_grace=5, bus=bus_config, instance="m-old")
    try:
        give(client, single, "kept")
        for seq in range(3):
            client.put(keys.fused("kept"), _fused("kept", seq))
        assert wait_for(lambda: single.metrics.get("frames_integrated_total") == 3, 10)
    finally:
        single.close()
    template = str(tmp_path / "{instance}")
    first = MapperService(state_dir=template, mapper_grace=5, bus=bus_config, instance="m-1")
    second = MapperService(state_dir=template, mapper_grace=5, bus=bus_config, instance="m-2")
    try:
        assert not (tmp_path / MapStore.FILE).exists() and (tmp_path / "m-1" / MapStore.FILE).exists()
        assert sorted(first.maps) == ["kept"] and first.maps["kept"].frames == 3 and second.maps == {}
        assert _snapshot(client, "kept").frames == 3                       # answered by the instance that holds it
    finally:
        second.close()
        first.close()

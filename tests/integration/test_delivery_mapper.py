"""The mapper's side of the delivery protocol (issue 12, failures 1 and 2) on a real zenoh router:
completion by seqs (the end-of-stream's ``0 .. frames-1`` less its ``skip``), ``missing`` in the
snapshot, an end-of-stream received again, the grace time, and a mapper that restarted (a real
process killed with SIGKILL, a service closed mid-job) or was down across the end-of-stream. Each
job is handed to the mapper on its owner key as the coordinator does (:mod:`tests.owners`); a
mapper restarted on its state folder declares the keys of the maps it saved by itself."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fusemap.mapping.store import MapStore
from fusemap.runtime.bus import payload_bytes, publish, wait_for
from fusemap.types.classes import CLASS_IDS, CLASS_LIST
from proto import Control, ErrorReply, FusedDetections, MapSnapshot, keys
from services.mapper.main import MapperService
from tests.owners import Instance, give
from tests.waiting import assert_stays

C = len(CLASS_LIST)
REPO = Path(__file__).resolve().parents[2]


def _fused(job: str, seq: int) -> bytes:
    """A fused frame with a chair 0.5 m along x per seq (each frame adds its own object) and the
    previous frame's chair again (one detection alone does not make an object in the map)."""
    xs = [0.5 * q for q in (seq, seq - 1) if q >= 0]
    p = np.full((len(xs), C), 0.2 / (C - 1), np.float32)
    p[:, CLASS_IDS["chair"]] = 0.8
    p /= p.sum(axis=1, keepdims=True)
    return FusedDetections(job, seq, float(seq), "fused+propsel", np.array([[x, 0.0, 0.45] for x in xs]),
                           np.tile([[0.4, 0.4, 0.9]], (len(xs), 1)), p, np.full(len(xs), 0.9, np.float32),
                           ["both"] * len(xs)).encode()


def _eos(session, job: str, frames: int, skip=None) -> None:
    publish(session, keys.lifecycle(job), Control(job, "end-of-stream", frames=frames,
                                                skip=None if skip is None else np.array(skip, np.int64)).encode())


def _ask(session, job: str):
    """The mapper's answer for ``job``: a MapSnapshot, an ErrorReply, or None when nobody answered."""
    replies = list(session.get(keys.map_(job), timeout=5))
    if not replies:
        return None
    r = replies[0]
    return ErrorReply.decode(payload_bytes(r.err)) if r.ok is None else MapSnapshot.decode(payload_bytes(r.ok))


def _snapshot(session, job: str) -> MapSnapshot:
    """The snapshot, asked again until a just-started mapper's queryable is reachable."""
    got = []
    assert wait_for(lambda: got.append(_ask(session, job)) or isinstance(got[-1], MapSnapshot), 20), got[-1:]
    return got[-1]


def _missing(snap: MapSnapshot):
    return None if snap.missing is None else snap.missing.tolist()


def _mapper_process(router: str, state: Path, instance: str, save_interval: float = 3600.0) -> subprocess.Popen:
    """``python -m services.mapper.main`` on the test router, its maps under ``state``."""
    env = {**os.environ, "FUSEMAP_ZENOH_CONNECT": router, "FUSEMAP_STATE_DIR": str(state),
           "FUSEMAP_INSTANCE": instance, "FUSEMAP_MAPPER_SAVE_INTERVAL": str(save_interval),
           "FUSEMAP_MAPPER_GRACE": "60", "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "services.mapper.main"], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _stop(proc: subprocess.Popen, sig=signal.SIGTERM) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stderr is not None:
            proc.stderr.close()


def test_a_killed_mapper_process_names_the_frames_it_lost_and_completes_when_they_are_re_sent(router, bus, tmp_path):
    """Failure 1: frames integrated after the last save die with a SIGKILLed mapper. The restarted
    one (it takes its saved job back by itself), given the end-of-stream again, names exactly those
    in ``missing``, stays incomplete, and completes with ``missing == []`` once they are re-sent."""
    client, job = bus(), "killed"
    first = _mapper_process(router, tmp_path, "mp-1")
    try:
        assert _ask(client, job) is None                                    # nobody holds the job yet
        owned = give(client, Instance("mapper", "mp-1"), job, timeout=30.0)       # up: the hand-over saves the (empty) map
        assert owned.frames == 0 and isinstance(_ask(client, job), MapSnapshot)
        db = sqlite3.connect(tmp_path / MapStore.FILE)                      # saved at once (the process reads on)
        try:
            assert db.execute("SELECT job FROM maps").fetchall() == [(job,)]
        finally:
            db.close()
        for seq in range(6):
            publish(client, keys.fused(job), _fused(job, seq))
        assert wait_for(lambda: _snapshot(client, job).frames == 6, 20)
    finally:
        _stop(first)                                                        # SIGTERM: saves what changed
    second = _mapper_process(router, tmp_path, "mp-2")
    try:
        assert _snapshot(client, job).frames == 6
        for seq in range(6, 10):
            publish(client, keys.fused(job), _fused(job, seq))
        assert wait_for(lambda: _snapshot(client, job).frames == 10, 20)
    finally:
        _stop(second, signal.SIGKILL)                                       # 6..9 were never saved
    third = _mapper_process(router, tmp_path, "mp-3")
    try:
        snap = _snapshot(client, job)
        assert snap.frames == 6 and not snap.complete and snap.missing is None   # no end-of-stream seen yet
        _eos(client, job, 10)
        assert wait_for(lambda: _missing(_snapshot(client, job)) == [6, 7, 8, 9], 10), _missing(_snapshot(client, job))
        # it waits for them (grace 60 s): what is tested is that the map does not complete, so it
        # is watched for a second
        def waits_for_them() -> bool:
            snap = _snapshot(client, job)
            return not snap.complete and snap.frames == 6

        assert_stays(waits_for_them, 1.0, interval=0.1, what="the map waits, incomplete, for the lost frames")
        for seq in range(6, 10):
            publish(client, keys.fused(job), _fused(job, seq))
        assert wait_for(lambda: _snapshot(client, job).complete, 20)
        snap = _snapshot(client, job)
        assert snap.frames == 10 and _missing(snap) == [] and len(snap.objects) == 9   # the last frame's chair was seen once
    finally:
        _stop(third)


def test_a_mapper_closed_mid_job_loses_the_frames_waiting_in_order_and_gets_them_back(bus_config, bus, tmp_path):
    """Frames waiting in InOrder for an earlier one are not in the map and not saved: a mapper
    closed then lacks them. After the end-of-stream the new one names them and the gap; the
    re-sent frames fill them in seq order and the map completes."""
    client, job = bus(), "closed"
    mapper = MapperService(state_dir=tmp_path, mapper_grace=60, mapper_save_interval=0, bus=bus_config, instance="mc-1")
    try:
        give(client, mapper, job)
        for seq in [0, 1, 2, 3, 4, 6, 7, 8, 9]:                              # 5 is lost on the way
            publish(client, keys.fused(job), _fused(job, seq))
        assert wait_for(lambda: mapper.maps.get(job) is not None and mapper.maps[job].frames == 5
                        and len(mapper._order[job]) == 4, 10)
    finally:
        mapper.close()                                                      # 6..9 still wait for 5 (2 s)
    restarted = MapperService(state_dir=tmp_path, mapper_grace=60, bus=bus_config, instance="mc-2")
    try:
        snap = _snapshot(client, job)
        assert snap.frames == 5 and snap.missing is None
        _eos(client, job, 10)
        assert wait_for(lambda: _missing(_snapshot(client, job)) == [5, 6, 7, 8, 9], 10)
        for seq in [9, 7, 8, 6]:                                            # re-sent, out of order: they wait for 5
            publish(client, keys.fused(job), _fused(job, seq))
        assert wait_for(lambda: _missing(_snapshot(client, job)) == [5], 10)
        assert not _snapshot(client, job).complete
        publish(client, keys.fused(job), _fused(job, 5))
        assert wait_for(lambda: _snapshot(client, job).complete, 10)
        snap = _snapshot(client, job)
        assert snap.frames == 10 and _missing(snap) == []
        m = restarted.maps[job]
        assert sorted(m.seqs) == list(range(10)) and m.missing == []
        assert len(snap.objects) == 9                                        # the last frame's chair was seen once
        assert [o.first_seq for o in snap.objects] == sorted(o.first_seq for o in snap.objects)
        publish(client, keys.fused(job), _fused(job, 3))                    # a duplicate after completion
        assert wait_for(lambda: restarted.metrics.get("duplicate_frames_total") == 1, 10)
        assert restarted.metrics.get("frames_integrated_total") == 5
    finally:
        restarted.close()


def test_a_mapper_down_across_the_end_of_stream_completes_on_the_re_published_one(bus_config, bus, tmp_path):
    """Failure 2: the source's end-of-stream came while no mapper ran. The next mapper holds the
    map but no expectation (``missing`` None, incomplete) until the end-of-stream is published
    again (the API's runner does every couple of seconds); then it completes at once."""
    client, job = bus(), "down"
    mapper = MapperService(state_dir=tmp_path, mapper_grace=60, bus=bus_config, instance="md-1")
    try:
        give(client, mapper, job)
        for seq in range(8):
            publish(client, keys.fused(job), _fused(job, seq))
        assert wait_for(lambda: job in mapper.maps and mapper.maps[job].frames == 8, 10)
    finally:
        mapper.close()
    _eos(client, job, 8)                                                    # nobody hears it (nobody holds the job)
    later = MapperService(state_dir=tmp_path, mapper_grace=60, bus=bus_config, instance="md-2")
    try:
        snap = _snapshot(client, job)
        assert snap.frames == 8 and not snap.complete and snap.missing is None
        # nothing re-announced yet: what is tested is that the map does not complete on its own
        assert_stays(lambda: not _snapshot(client, job).complete, 0.5, interval=0.1,
                     what="the map incomplete until the end-of-stream is published again")

        def re_published() -> bool:                                         # the runner's loop
            _eos(client, job, 8)
            return wait_for(lambda: _snapshot(client, job).complete, 1.0)

        assert wait_for(re_published, 20)
        snap = _snapshot(client, job)
        assert snap.frames == 8 and _missing(snap) == []
        assert later.metrics.get("jobs_completed_total") == 1
    finally:
        later.close()


def test_end_of_stream_skip_received_again_and_a_complete_map_ignoring_it(bus_config, bus, tmp_path):
    """Seqs in ``skip`` are not waited for and not missing; a later end-of-stream replaces the
    expectation of an incomplete map; a complete map ignores one; frames never integrated do not
    count; the kept answer changes with ``missing`` even when the frame count does not."""
    client, job = bus(), "skips"
    mapper = MapperService(state_dir=tmp_path, mapper_grace=60, bus=bus_config, instance="ms-1")
    try:
        give(client, mapper, job)
        sent = [q for q in range(10) if q not in (3, 7)]
        for seq in sent:
            publish(client, keys.fused(job), _fused(job, seq))
        assert wait_for(lambda: job in mapper.maps and mapper.maps[job].frames == 8, 10)
        before = _snapshot(client, job)
        assert before.missing is None and before.frames == 8
        _eos(client, job, 10)
        assert wait_for(lambda: _missing(_snapshot(client, job)) == [3, 7], 10)   # same frames, a new answer
        _eos(client, job, 10, skip=[3])
        assert wait_for(lambda: _missing(_snapshot(client, job)) == [7], 10)
        assert not _snapshot(client, job).complete
        _eos(client, job, 10, skip=[3, 7])
        assert wait_for(lambda: _snapshot(client, job).complete, 10)
        snap = _snapshot(client, job)
        assert snap.frames == 8 and _missing(snap) == []
        _eos(client, job, 12)                                               # complete: ignored
        # an ignored end-of-stream leaves no trace to wait for: the map is watched and must not change
        def unchanged() -> bool:
            snap = _snapshot(client, job)
            return snap.complete and _missing(snap) == [] and snap.frames == 8

        assert_stays(unchanged, 0.5, interval=0.1, what="the complete map unchanged by a later end-of-stream")
        publish(client, keys.fused(job), _fused(job, 7))                    # too late: not integrated
        assert wait_for(lambda: mapper.metrics.get("late_frames_total") == 1, 10)
        assert _snapshot(client, job).frames == 8

        quick = "quick"                                                     # everything failed in fusion
        give(client, mapper, quick)
        _eos(client, quick, 3, skip=[0, 1, 2])
        assert wait_for(lambda: isinstance(_ask(client, quick), MapSnapshot) and _ask(client, quick).complete, 10)
        snap = _snapshot(client, quick)
        assert snap.frames == 0 and _missing(snap) == [] and snap.objects == []
    finally:
        mapper.close()


def test_the_grace_time_completes_without_the_missing_frames_and_names_them_after_a_restart(bus_config, bus,
                                                                                            tmp_path):
    """With nobody re-sending (a live bridge), the grace time after the LAST end-of-stream
    completes the map; ``missing`` names what it completed without, and a restarted mapper
    still says so (it is saved with the map)."""
    client, job = bus(), "grace"
    grace = 2.0
    mapper = MapperService(state_dir=tmp_path, mapper_grace=grace, bus=bus_config, instance="mg-1")
    try:
        give(client, mapper, job)
        for seq in [0, 1, 2, 3, 6, 7]:
            publish(client, keys.fused(job), _fused(job, seq))
        assert wait_for(lambda: job in mapper.maps and mapper.maps[job].frames == 6, 10)
        t0 = time.monotonic()
        _eos(client, job, 8)
        # the grace time is what is tested: the map stays incomplete within it ...
        assert_stays(lambda: not _snapshot(client, job).complete, 1.2, interval=0.1,
                     what="the map incomplete within the grace time")
        _eos(client, job, 8)                                                # again: the grace clock restarts
        last = time.monotonic()
        # ... and, the clock restarted, past the first end-of-stream's grace time too
        assert_stays(lambda: not _snapshot(client, job).complete, t0 + grace + 0.5 - time.monotonic(), interval=0.1,
                     what="the map incomplete past the first end-of-stream's grace time")
        snap = _snapshot(client, job)
        assert not snap.complete and _missing(snap) == [4, 5]
        assert wait_for(lambda: _snapshot(client, job).complete, 10)
        assert time.monotonic() - last >= grace
        snap = _snapshot(client, job)
        assert snap.frames == 6 and _missing(snap) == [4, 5]
        assert mapper.metrics.get("jobs_completed_missing_total") == 1
    finally:
        mapper.close()
    restarted = MapperService(state_dir=tmp_path, mapper_grace=grace, bus=bus_config, instance="mg-2")
    try:
        snap = _snapshot(client, job)
        assert snap.complete and _missing(snap) == [4, 5] and snap.frames == 6
    finally:
        restarted.close()


@pytest.mark.parametrize("missing", [None, [2, 5]])
def test_a_maps_missing_survives_the_store_and_old_rows_load_without_it(tmp_path, missing):
    import json
    import sqlite3

    from fusemap.mapping import ObjectMap
    from fusemap.mapping.store import MapStore
    from fusemap.runtime.wire import cuboids_from_message

    m = ObjectMap("stored", CLASS_LIST)
    for seq in (0, 1, 3, 4):
        m.integrate(seq, cuboids_from_message(FusedDetections.decode(_fused("stored", seq))))
    m.finish(None if missing is None else set(missing))
    store = MapStore.open(tmp_path / MapStore.FILE)
    store.save(m)
    store.close()
    store = MapStore.open(tmp_path / MapStore.FILE)
    (loaded,), _ = (lambda r: (list(r[0].values()), r[1]))(store.load_all())
    assert loaded.complete and loaded.missing == missing
    store.close()
    db = sqlite3.connect(tmp_path / MapStore.FILE)                          # a row written before it was kept
    (meta,) = db.execute("SELECT meta FROM maps").fetchone()
    d = json.loads(meta)
    d.pop("missing")
    db.execute("UPDATE maps SET meta = ?", (json.dumps(d),))
    db.commit()
    db.close()
    store = MapStore.open(tmp_path / MapStore.FILE)
    maps, problems = store.load_all()
    store.close()
    assert problems == [] and maps["stored"].missing is None and maps["stored"].frames == 4
    assert ObjectMap.from_dict(m.to_dict()).missing == missing


def test_one_jobs_failure_in_the_grace_loop_stops_no_other_job(bus_config, bus, tmp_path, monkeypatch):
    """Issue 30, failure 3: the mapper's background loop (saves, in-order release, grace
    completion for every job) survives a job whose completion raises: the failure is counted and
    logged, and another job missing a frame still completes at its grace time."""
    client, grace = bus(), 1.0
    mapper = MapperService(state_dir=tmp_path, mapper_grace=grace, bus=bus_config, instance="mb-1")
    real = mapper._maybe_finish

    def poisoned(job, force=False):                       # one job's map breaks the loop's work for it
        if job == "poisoned":
            raise OverflowError("Python int too large to convert to C long")
        return real(job, force)

    monkeypatch.setattr(mapper, "_maybe_finish", poisoned)
    try:
        for job in ("poisoned", "ok"):
            give(client, mapper, job)
        for job in ("poisoned", "ok"):
            for seq in (0, 1, 3):
                publish(client, keys.fused(job), _fused(job, seq))
        assert wait_for(lambda: all(j in mapper.maps and mapper.maps[j].frames == 3 for j in ("poisoned", "ok")), 10)
        for job in ("poisoned", "ok"):
            _eos(client, job, 4)
        assert wait_for(lambda: _snapshot(client, "ok").complete, 10)
        assert _missing(_snapshot(client, "ok")) == [2] and not _snapshot(client, "poisoned").complete
        assert wait_for(lambda: mapper.metrics.get("loop_errors_total", loop="grace") >= 2, 10)
        assert mapper._timer.is_alive()
    finally:
        mapper.close()


@pytest.mark.parametrize("action", ["end-of-stream", "cancel", "start"])
def test_a_control_whose_job_is_not_its_keys_is_refused(bus_config, bus, tmp_path, action):
    """Issue 30: a control put on one job's key naming another job in its payload reaches neither:
    refused and counted like any message that breaks the contract (key and payload agree, checked
    in one place for every message kind). Both jobs are the mapper's (it hears only the lifecycle
    keys of jobs handed to it). A start on the job's own lifecycle key is refused too (the
    lifecycle key carries end-of-stream and cancel only): a mapper takes a job only on its owner
    key, and the map is not begun again."""
    client = bus()
    mapper = MapperService(state_dir=tmp_path, mapper_grace=30, bus=bus_config, instance="mk-1")
    try:
        for job in ("victim", "other"):
            give(client, mapper, job)
        publish(client, keys.fused("victim"), _fused("victim", 0))
        assert wait_for(lambda: "victim" in mapper.maps and mapper.maps["victim"].frames == 1, 10)
        publish(client, keys.lifecycle("other"), Control("victim", action, frames=1 if action == "end-of-stream"
                                                       else None).encode())
        assert wait_for(lambda: mapper.metrics.get("bad_messages_total", key="lifecycle") == 1, 10)
        for job in ("victim", "other"):
            assert job not in mapper.expected and not mapper.maps[job].complete
        assert mapper.maps["victim"].frames == 1 and mapper.maps["other"].frames == 0
        if action == "start":
            held = mapper.maps["victim"]
            publish(client, keys.lifecycle("victim"), Control("victim", "start").encode())
            publish(client, keys.fused("victim"), _fused("victim", 1))          # after it, on the same session
            assert wait_for(lambda: held.frames == 2, 10)
            assert mapper.maps["victim"] is held                             # the map was not begun again
            assert wait_for(lambda: mapper.metrics.get("bad_messages_total", key="lifecycle") == 2, 10)   # refused
            assert sorted(mapper.maps) == ["other", "victim"] and not mapper.maps["victim"].complete
    finally:
        mapper.close()

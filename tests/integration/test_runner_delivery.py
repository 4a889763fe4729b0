"""The runner's side of the delivery protocol (issue 12, failures 1, 2, 8, 11), on a real router
with the real source service and the real mapper (restarted, down across end-of-stream, busy,
gone): a job ends ``completed`` only when its map holds every frame the source sent, frames a
restarted mapper lost are re-sent, what cannot be recovered ends the job ``degraded`` naming the
seqs, fusion failing every frame ends it ``failed`` with fusion's error. Also the concurrent-jobs
cap (429), retention by count and by age, and map queries a busy mapper does not answer in time
(the kept map, marked stale; 503 only with no mapper, or busy with nothing kept).

Fusion is a stand-in (this is about the runner, not fusion): it answers each frame with an empty
FusedDetections, or a FrameError for the seqs it is told to fail, and drops the seqs it is told
to drop; it can be held (frames wait) to order what the mapper sees.
"""

from __future__ import annotations

import queue
from contextlib import contextmanager
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from fusemap.runtime.bus import BusConfig, open_session, payload_bytes, publish, wait_for
from fusemap.runtime.bridge import LiveBridge
from fusemap.types.classes import CLASS_LIST
from proto import Control, FrameError, FrameMessage, FusedDetections, keys
from services.api.app import create_app
from services.coordinator.main import CoordinatorService
from fusemap.runtime.seq_ranges import compact_ranges, seq_ranges
from fusemap.jobs.delivery import delivery_verdict
from services.mapper.main import MapperService
from services.source.main import SourceService
from tests.conftest import wait_state
from tests.waiting import assert_stays, wait_until
from tests.owners import OwnerKey

TINY = {"source": "miniroom:1", "mode": "3d", "options": {"size": "64x48", "time": "day"}}
# short waits: end-of-stream again every 0.5 s, a re-send round once the job is quiet for 1 s
FAST = {"eos_interval": 0.5, "resend_wait": 1.0, "resend_rounds": 2, "map_timeout": 20.0}
MAP_QUERIES = {"query_timeout": 2.0, "kept_timeout": 0.5}          # the API's map reader
FUSION_ERROR = "ValueError: the 3D branch gave a non-finite cuboid"


def job_body(frames: int, window: int = 2) -> dict:
    return {**TINY, "options": {**TINY["options"], "frames": frames, "window": window}}


def fused(job: str, seq: int) -> bytes:
    return FusedDetections(job, seq, float(seq), "3d", np.zeros((0, 3)), np.zeros((0, 3)),
                           np.zeros((0, len(CLASS_LIST)), np.float32), np.zeros(0, np.float32), [],
                           timings={"fuse": 0.001}).encode()


class StandInFusion:
    """Fuses every frame (an empty FusedDetections) on a thread of its own, in arrival order:
    ``fail`` seqs get a FrameError instead, ``drop`` seqs get nothing; ``flowing`` cleared holds
    the frames back until it is set again, and :meth:`hold_from` holds back those from a seq on.
    ``seen`` lists every (job, seq) that arrived."""

    def __init__(self, bus_config: BusConfig, fail=(), drop=(), fail_all: bool = False):
        self.session = open_session(bus_config)
        self.fail, self.drop, self.fail_all = set(fail), set(drop), fail_all
        self.flowing = threading.Event()
        self.flowing.set()
        self.until: int | None = None                  # frames from this seq on wait
        self._moved = threading.Event()                # set by hold_from: a held frame looks again
        self.seen: list[tuple[str, int]] = []
        self._queue: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        self.sub = self.session.declare_subscriber(keys.ALL_JOB_FRAMES, self._on_frame)
        self.owner_key = OwnerKey(self.session)        # the coordinator hands it every job

    def _on_frame(self, sample) -> None:
        msg = FrameMessage.decode(payload_bytes(sample))
        self.seen.append((msg.job, msg.seq))
        self._queue.put((msg.job, msg.seq))

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                job, seq = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            while not self.flowing.wait(0.1) or (self.until is not None and seq >= self.until):
                if self._stop.is_set():
                    return
                self._moved.wait(0.1)                  # until hold_from moves the limit (or a stop is looked for)
                self._moved.clear()
            if seq in self.drop:
                continue
            if self.fail_all or seq in self.fail:
                publish(self.session, keys.frame_errors(job), FrameError(job, seq, "fusion", FUSION_ERROR).encode())
            else:
                publish(self.session, keys.fused(job), fused(job, seq))

    def hold_from(self, seq: int | None) -> None:
        """Frames from ``seq`` on wait (None: none waits)."""
        self.until = seq
        self._moved.set()

    def times_seen(self, job: str, seq: int) -> int:
        return sum(1 for j, q in self.seen if (j, q) == (job, seq))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.sub.undeclare()
        self.owner_key.close()
        self.session.close()


class Stack:
    """A source service, a mapper (which the test may stop and start again on the same state
    folder) and a stand-in fusion on the test router; ``api()`` makes the app."""

    def __init__(self, bus_config: BusConfig, tmp_path, grace: float = 5.0):
        self.bus_config, self.tmp, self.grace = bus_config, tmp_path, grace
        self.data = tmp_path / "data"
        self.data.mkdir(parents=True)
        self.source = SourceService(bus=bus_config, data_root=self.data, instance="src1")
        self.mapper: MapperService | None = None
        self.mappers = 0
        self.start_mapper()
        self.fusion: StandInFusion | None = None

    def start_mapper(self) -> MapperService:
        self.mappers += 1
        self.mapper = MapperService(bus=self.bus_config, state_dir=self.tmp / "mapper", mapper_grace=self.grace,
                                    instance=f"m{self.mappers}")
        return self.mapper

    def stop_mapper(self) -> None:
        self.mapper.close()
        self.mapper = None

    def with_fusion(self, **kw) -> StandInFusion:
        self.fusion = StandInFusion(self.bus_config, **kw)
        return self.fusion

    def app(self):
        return create_app(bus=self.bus_config, data_root=self.data, map_options=MAP_QUERIES)

    @contextmanager
    def coordinator(self, delivery=None, stall_timeout: float = 3.0, **settings):
        """A real coordinator with FAST's waits (and ``delivery``'s), for the block."""
        service = CoordinatorService(bus=self.bus_config, delivery={**FAST, **(delivery or {})},
                                     job_stall_timeout=stall_timeout, map_query_timeout=2.0, **settings)
        self.coordinator_service = service
        try:
            yield service.coordinator
        finally:
            service.close()

    @contextmanager
    def api(self, delivery=None, **settings):
        """The API (a TestClient) and a coordinator (``client.coordinator``) for the block."""
        with self.coordinator(delivery, **settings) as coordinator, TestClient(self.app()) as client:
            client.coordinator, client.coordinator_service = coordinator, self.coordinator_service
            yield client

    def close(self) -> None:
        if self.fusion is not None:
            self.fusion.close()
        if self.mapper is not None:
            self.mapper.close()
        self.source.close()


@pytest.fixture
def stack(bus_config, tmp_path):
    s = Stack(bus_config, tmp_path)
    try:
        yield s
    finally:
        s.close()


def integrated(mapper: MapperService | None, job: str) -> int:
    m = mapper.maps.get(job) if mapper is not None else None
    return m.frames if m is not None else 0


# -- the seq ranges -----------------------------------------------------------------------------
def test_seqs_are_named_as_compact_ranges():
    assert seq_ranges([9, 3, 4, 5, 5]) == [(3, 5), (9, 9)] and seq_ranges([]) == []
    assert compact_ranges({3, 4, 5, 9}) == "3-5, 9" and compact_ranges([]) == ""
    assert compact_ranges(range(0, 100, 2), limit=3) == "0, 2, 4, ... (47 more in 47 more ranges)"
    assert delivery_verdict(10, 10, set(), set(), 0, None, 0) == ("completed", None)
    state, error = delivery_verdict(10, 7, {3}, {5, 6}, 0, "fusion: boom", 2)
    assert state == "degraded" and error == ("3 of 10 frames are not in the map: 1 failed in fusion (seqs 3; first "
                                             "error: fusion: boom); 2 lost on the way and not recovered after 2 "
                                             "re-send rounds (seqs 5-6)")
    assert delivery_verdict(4, 0, {0, 1, 2, 3}, set(), 0, "fusion: boom", 0) == (
        "failed", "fusion failed every frame (4 of 4; seqs 0-3): first error: fusion: boom")


# -- failures 1 and 2: a mapper that restarts, or is down across end-of-stream -----------------------
def test_a_mapper_restarted_mid_job_gets_the_frames_it_lost_again(stack):
    fusion = stack.with_fusion()
    frames = 30
    fusion.hold_from(8)
    with stack.api() as client:
        runner = client.coordinator
        job = client.post("/jobs", json=job_body(frames)).json()["id"]
        assert wait_for(lambda: integrated(stack.mapper, job) == 8, 30)
        stack.stop_mapper()                                   # saves what it has (0-7), then is gone
        fusion.hold_from(16)                                  # 8-15 fused while no mapper is up: lost to it
        assert wait_for(lambda: runner.get(job).frames_fused == 16, 30)
        stack.start_mapper()                                  # the same state folder: the map so far
        assert sorted(stack.mapper.maps[job].seqs) == list(range(8))
        # its subscriptions reach the router: they are declared before its map queryable, which
        # answers the API once it is reachable (stale False: not the API's kept copy)
        wait_until(lambda: client.get(f"/jobs/{job}/map").json().get("stale") is False, 10,
                   what="the restarted mapper answering through the router")
        fusion.hold_from(None)
        body = wait_state(client, job)
        assert body["state"] == "completed" and body["error"] is None, body
        f = body["frames"]
        assert f == {"total": frames, "sent": frames, "fused": frames, "failed": 0, "skipped": 0, "skipped_lag": 0, "integrated": frames, "resent": 8,
                     "missing": 0, "failed_seqs": "", "missing_seqs": ""}, f
        assert client.get(f"/jobs/{job}/map").json()["frames"] == frames
    m = stack.mapper.maps[job]
    assert m.complete and sorted(m.seqs) == list(range(frames))
    assert [q for q in range(frames) if fusion.times_seen(job, q) != 1] == list(range(8, 16))   # exactly the lost
    assert all(fusion.times_seen(job, q) == 2 for q in range(8, 16))


def test_a_source_killed_mid_stream_and_started_again_gets_the_job_delivered(stack, bus_config, tmp_path):
    """The source service as a process, SIGKILLed with frames 0-7 sent of 12 and started again
    under the same instance id: it knows nothing of the job, so the runner takes the delivery
    over (end-of-stream for all 12, a re-send of 8-11 from the restarted source) and the job
    completes with every frame, instead of waiting for a stream that no longer exists."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    stack.source.close()                                      # this test's source is a process, to be killed
    fusion = stack.with_fusion()
    fusion.hold_from(6)                                       # 0-5 fused, 6-7 in flight: the window (2) is full
    env = {**os.environ, "FUSEMAP_ZENOH_CONNECT": bus_config.connect[0], "FUSEMAP_DATA_ROOT": str(stack.data),
           "FUSEMAP_INSTANCE": "src-p", "FUSEMAP_LOG_LEVEL": "WARNING"}
    repo = Path(__file__).resolve().parents[2]

    def start() -> subprocess.Popen:
        log = open(tmp_path / "source.log", "ab")
        return subprocess.Popen([sys.executable, "-m", "services.source.main"], env=env, cwd=repo, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)

    procs = [start()]
    try:
        # resend_wait at its default (3 s, not FAST's 1 s): the restarted source builds the job's
        # world before its first re-sent frame (1.2 s seen on a busy machine), and a second round
        # within that time would send 8-11 twice
        with stack.api(delivery={"source_lost": 8.0, "resend_wait": 3.0}) as client:
            runner = client.coordinator
            assert wait_for(lambda: runner._sources.ids("source") == ["src-p"], 60)
            job = client.post("/jobs", json=job_body(12)).json()["id"]
            assert wait_for(lambda: runner.get(job).frames_sent == 8, 60), runner.get(job)
            os.killpg(procs[0].pid, signal.SIGKILL)
            procs[0].wait(10)
            procs.append(start())                             # the same instance id, no memory of the job
            fusion.hold_from(None)
            body = wait_state(client, job, timeout=90)
        assert body["state"] == "completed" and body["error"] is None, body
        f = body["frames"]
        # 8-11 re-sent by the restarted source; 6-7 (held in the fusion) and 4-5 too when the map had
        # not integrated them yet when the runner took over (a busy machine): never more than 8
        assert (f["total"], f["sent"], f["fused"], f["integrated"]) == (12, 12, 12, 12), f
        assert 4 <= f["resent"] <= 8, f
        seen = [fusion.times_seen(job, q) for q in range(12)]
        assert seen[:4] == [1] * 4 and seen[8:] == [1] * 4, seen          # 8-11 came once, re-sent
        assert all(n in (1, 2) for n in seen[4:8]), seen
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)


def test_a_mapper_down_across_end_of_stream_completes_the_map_when_it_is_back(stack):
    fusion = stack.with_fusion()
    frames = 12
    fusion.hold_from(4)
    with stack.api() as client:
        job = client.post("/jobs", json=job_body(frames)).json()["id"]
        assert wait_for(lambda: integrated(stack.mapper, job) == 4, 30)
        stack.stop_mapper()
        fusion.hold_from(None)
        assert wait_for(lambda: stack.source.streams[job].state == "ended", 30)   # its end-of-stream: nobody heard
        # the runner re-publishes it to nobody: what is tested is that the job does not end meanwhile
        assert_stays(lambda: client.get(f"/jobs/{job}").json()["state"] == "running", 2.0, interval=0.1,
                     what="the job running while no mapper is up")
        stack.start_mapper()
        body = wait_state(client, job, timeout=40)
        assert body["state"] == "completed" and body["error"] is None, body
        assert body["frames"]["integrated"] == frames and body["frames"]["resent"] == frames - 4, body
    assert stack.mapper.maps[job].complete and sorted(stack.mapper.maps[job].seqs) == list(range(frames))
    assert [q for q in range(frames) if fusion.times_seen(job, q) == 2] == list(range(4, frames))


def test_frames_that_never_arrive_end_the_job_degraded_naming_them(stack):
    fusion = stack.with_fusion(drop={3, 4})                  # lost on the way, every time
    with stack.api(stall_timeout=2.0) as client:
        job = client.post("/jobs", json=job_body(8, window=4)).json()["id"]
        body = wait_state(client, job, timeout=60)
    assert body["state"] == "degraded", body
    assert body["error"] == ("2 of 8 frames are not in the map: 2 lost on the way and not recovered after 2 re-send "
                             "rounds (seqs 3-4)"), body
    f = body["frames"]
    assert (f["sent"], f["fused"], f["integrated"], f["missing"], f["missing_seqs"], f["resent"]) == \
        (8, 6, 6, 2, "3-4", 4), f
    assert fusion.times_seen(job, 3) == 3 and fusion.times_seen(job, 4) == 3      # sent, then 2 re-send rounds
    assert fusion.times_seen(job, 2) == 1                                          # only the missing are re-sent
    m = stack.mapper.maps[job]
    assert m.complete and sorted(m.seqs) == [0, 1, 2, 5, 6, 7]


def test_fusemap_job_reports_a_degraded_job_and_exits_1_naming_the_missing_frames(stack, capsys):
    """The real command against the real API on uvicorn: a job whose map ends without seq 3
    reports its map as a completed one would, then names what is missing, and exits 1."""
    from fusemap.cli import main
    from fusemap.cli.job import DEGRADED_EXIT
    from tests.conftest import serving

    stack.with_fusion(drop={3})
    with stack.coordinator(stall_timeout=2.0), serving(stack.app()) as url:
        code = main(["job", "--api", url, "--source", TINY["source"], "--mode", "3d", "--option", "frames=6",
                     "--option", "size=64x48", "--option", "window=4", "--timeout", "120"])
    out, err = capsys.readouterr()
    assert code == DEGRADED_EXIT == 1, err
    assert "per-frame stage seconds" in out and "OMQ" in out                    # the map is reported
    assert err.splitlines()[-1].startswith("fusemap: warning: job ") and err.splitlines()[-1].endswith(
        "degraded: 1 of 6 frames are not in the map: 1 lost on the way and not recovered after 2 re-send rounds "
        "(seqs 3)"), err


def test_fusemap_job_json_reports_the_real_apis_final_job(stack, capsys):
    """`fusemap job --json` against the real API on uvicorn and the real coordinator (the CLI's
    own tests use a canned server): one JSON document with the job as it ended, its map's URL
    and the evaluation against the scene's ground truth (the stand-in fusion's map is empty)."""
    import json

    from fusemap.cli import main
    from tests.conftest import serving

    stack.with_fusion()
    with stack.coordinator(), serving(stack.app()) as url:
        code = main(["job", "--api", url, "--source", TINY["source"], "--mode", "3d", "--option", "frames=4",
                     "--option", "size=64x48", "--json", "--timeout", "120"])
    out, err = capsys.readouterr()
    assert code == 0, err
    doc = json.loads(out)
    job = doc["job"]
    assert job["state"] == "completed" and job["frames"]["integrated"] == 4 and job["error"] is None, job
    assert doc["map"] == f"{url}/v1/jobs/{job['id']}/map"
    assert doc["evaluation"]["TP"] == 0 and doc["evaluation"]["FP"] == 0 and doc["evaluation"]["FN"] > 0


# -- fusion's FrameErrors ------------------------------------------------------------------------------
def test_fusion_failing_every_frame_fails_the_job_with_fusions_error(stack):
    stack.with_fusion(fail_all=True)
    with stack.api() as client:
        job = client.post("/jobs", json=job_body(6, window=8)).json()["id"]
        body = wait_state(client, job, timeout=30)
    assert body["state"] == "failed", body
    assert body["error"] == f"fusion failed every frame (6 of 6; seqs 0-5): first error: fusion: {FUSION_ERROR}"
    f = body["frames"]
    assert (f["failed"], f["failed_seqs"], f["integrated"]) == (6, "0-5", 0), f
    assert stack.mapper.maps[job].complete                   # the mapper was told to skip them all


def test_a_source_is_not_stalled_by_fusion_failing_every_frame(stack):
    """A small window and a short stall timeout: the frames fusion could not fuse free their
    places in the window (their FrameErrors), so every frame is sent and the job fails naming
    fusion's error, instead of the source stalling with 'no frame fused'."""
    stack.with_fusion(fail_all=True)
    with stack.api(stall_timeout=1.5) as client:
        job = client.post("/jobs", json=job_body(10, window=2)).json()["id"]
        body = wait_state(client, job, timeout=30)
    assert body["state"] == "failed", body
    assert body["error"] == f"fusion failed every frame (10 of 10; seqs 0-9): first error: fusion: {FUSION_ERROR}"


def test_a_frame_fusion_could_not_fuse_ends_the_job_degraded_naming_it(stack):
    stack.with_fusion(fail={2, 5})
    with stack.api() as client:
        job = client.post("/jobs", json=job_body(7, window=8)).json()["id"]
        body = wait_state(client, job, timeout=30)
    assert body["state"] == "degraded", body
    assert body["error"] == ("2 of 7 frames are not in the map: 2 failed in fusion (seqs 2, 5; first error: "
                             f"fusion: {FUSION_ERROR})"), body
    f = body["frames"]
    assert (f["fused"], f["failed"], f["integrated"], f["resent"], f["missing"]) == (5, 2, 5, 0, 0), f
    assert sorted(stack.mapper.maps[job].seqs) == [0, 1, 3, 4, 6]


def test_a_live_job_whose_map_completes_without_a_frame_is_degraded(bus_config, tmp_path, bus):
    stack = Stack(bus_config, tmp_path, grace=1.0)
    try:
        session = bus()
        with stack.api() as client:
            created = client.post("/jobs", json={"source": "live", "mode": "3d"}).json()
            job = created["id"]
            assert wait_for(lambda: job in stack.mapper.maps, 10)
            for seq in (0, 1, 3):
                publish(session, keys.fused(job), fused(job, seq))
            assert wait_for(lambda: integrated(stack.mapper, job) == 3, 10)
            LiveBridge(session, job, created["bridge_token"]).end(4)
            body = wait_state(client, job, timeout=20)              # the mapper's grace: 1 s
        assert body["state"] == "degraded", body
        assert body["error"] == ("1 of 4 frames are not in the map: 1 lost on the way and not recovered (a live job has no "
                                 "source to re-send them from) (seqs 2)"), body
        assert body["frames"]["integrated"] == 3 and body["frames"]["missing_seqs"] == "2"
    finally:
        stack.close()


def test_a_forged_end_of_stream_is_refused_and_the_job_completes_whole(stack, bus):
    """Issue 30, failure 1: an end-of-stream announcing 3 frames, put by another session while 12
    stream, had the mapper complete the map early and the job end `completed` with 4 frames. Now
    the mapper hears an end-of-stream from the coordinator alone (the job's lifecycle key); one on
    the job's control key is the coordinator's to check, and a job that streams from its source
    takes none from there: refused, counted and logged, and the job completes with every frame."""
    fusion = stack.with_fusion()
    fusion.hold_from(4)
    rogue = bus()
    with stack.api() as client:
        job = client.post("/jobs", json=job_body(12)).json()["id"]
        assert wait_for(lambda: integrated(stack.mapper, job) == 4, 30)
        publish(rogue, keys.control(job), Control(job, "end-of-stream", frames=3).encode())
        service = client.coordinator_service
        assert wait_for(lambda: service.metrics.get("controls_refused_total", reason="not-live") == 1, 10)
        assert_stays(lambda: not stack.mapper.maps[job].complete and job not in stack.mapper.expected, 1.0,
                     what="the mapper told no end-of-stream")
        fusion.hold_from(None)
        body = wait_state(client, job, timeout=60)
    assert body["state"] == "completed", body
    f = body["frames"]
    assert (f["sent"], f["fused"], f["integrated"], f["missing"]) == (12, 12, 12, 0), f


def test_a_live_job_nobody_feeds_ends_failed_saying_so_and_frees_its_slot(stack, monkeypatch):
    """Issue 30: four live jobs with no bridge held every slot for ever; now each ends failed
    after FUSEMAP_JOB_LIVE_IDLE_TIMEOUT seconds without a frame, and new jobs are taken again."""
    monkeypatch.setenv("FUSEMAP_JOBS_MAX_ACTIVE", "2")
    monkeypatch.setenv("FUSEMAP_JOB_LIVE_IDLE_TIMEOUT", "1.5")
    with stack.api() as client:
        jobs = [client.post("/jobs", json={"source": "live"}).json()["id"] for _ in range(2)]
        assert client.post("/jobs", json={"source": "live"}).status_code == 429
        for job in jobs:
            body = wait_state(client, job, timeout=20)
            assert body["state"] == "failed" and body["error"] == (
                "no frame of this live job for 1.5 s: it ended without its end-of-stream (the bridge stopped?); "
                "its map so far stays with the mapper"), body
            assert body["finished"] - body["started"] >= 1.5
        assert client.post("/jobs", json={"source": "live"}).status_code == 202


# -- the concurrent-jobs cap ---------------------------------------------------------------------------
def test_jobs_beyond_the_cap_are_refused_with_429(stack, monkeypatch):
    monkeypatch.setenv("FUSEMAP_JOBS_MAX_ACTIVE", "2")        # through the settings
    fusion = stack.with_fusion()
    fusion.flowing.clear()                                    # the scene job stays running
    with stack.api() as client:
        first = client.post("/jobs", json=job_body(5)).json()["id"]
        live = client.post("/jobs", json={"source": "live"}).json()["id"]
        r = client.post("/jobs", json={"source": "live"})
        assert r.status_code == 429, r.text
        assert r.json() == {"field": "jobs", "error": "2 jobs are queued or running, the most this stack runs at once "
                                                      "(FUSEMAP_JOBS_MAX_ACTIVE=2); wait for one to end, or cancel one"}
        assert r.headers["retry-after"] == "10"
        assert client.post("/jobs", json=job_body(5)).status_code == 429
        assert len(client.get("/jobs").json()["jobs"]) == 2   # the refused ones were never jobs
        assert client.post(f"/jobs/{live}/cancel").status_code == 202
        r = client.post("/jobs", json={"source": "live"})     # a slot is free again
        assert r.status_code == 202, r.text
        assert client.post("/jobs", json={"source": "live"}).status_code == 429
        fusion.flowing.set()
        assert wait_state(client, first)["state"] == "completed"
        assert client.post("/jobs", json={"source": "live"}).status_code == 202


# -- retention -----------------------------------------------------------------------------------------
def test_ended_jobs_beyond_the_retained_count_are_deleted_with_their_maps(stack):
    with stack.api(jobs_retain=2) as client:
        ids = []
        for _ in range(3):
            ids.append(client.post("/jobs", json={"source": "live"}).json()["id"])
            assert wait_for(lambda: ids[-1] in stack.mapper.maps, 10)
        for job in ids:
            client.post(f"/jobs/{job}/cancel")
            wait_state(client, job, timeout=10)               # they end in this order
        assert wait_for(lambda: client.get(f"/jobs/{ids[0]}").status_code == 404, 10)
        assert [j["id"] for j in client.get("/jobs").json()["jobs"]] == ids[1:]
        assert wait_for(lambda: ids[0] not in stack.mapper.maps, 10)          # the mapper dropped its map
        assert ids[1] in stack.mapper.maps and ids[2] in stack.mapper.maps
        running = client.post("/jobs", json={"source": "live"}).json()["id"]   # running jobs are never deleted
        # what is tested is that retention deletes nothing more: the jobs are watched for 2.5 s
        assert_stays(lambda: {j["id"] for j in client.get("/jobs").json()["jobs"]} == {ids[1], ids[2], running}, 2.5,
                     interval=0.1, what="the two retained jobs and the running one kept")


def test_ended_jobs_older_than_the_retained_seconds_are_deleted(stack):
    with stack.api(jobs_retain_seconds=1.0) as client:
        old = client.post("/jobs", json={"source": "live"}).json()["id"]
        running = client.post("/jobs", json={"source": "live"}).json()["id"]
        assert wait_for(lambda: old in stack.mapper.maps, 10)
        client.post(f"/jobs/{old}/cancel")
        ended = time.monotonic()
        assert client.get(f"/jobs/{old}").status_code == 200
        assert wait_for(lambda: client.get(f"/jobs/{old}").status_code == 404, 10)
        assert time.monotonic() - ended >= 0.9                # not before its time
        assert wait_for(lambda: old not in stack.mapper.maps, 10)
        assert client.get(f"/jobs/{running}").json()["state"] == "running"


# -- failure 8: map queries while the mapper is busy, and with no mapper ---------------------------------
def hold(lock):
    """Hold ``lock`` on a thread of its own (a mapper busy integrating) until the function it
    returns is called: that lets go and waits for the thread (a test that failed before calling
    it lets go after 30 s)."""
    held, done = threading.Event(), threading.Event()

    def run():
        with lock:
            held.set()
            done.wait(30)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    assert held.wait(5)

    def release() -> None:
        done.set()
        t.join(5)

    return release


def test_a_busy_mapper_is_answered_from_the_kept_map_and_503_only_without_one(stack, bus):
    session = bus()
    with stack.api() as client:
        job, other = (client.post("/jobs", json={"source": "live"}).json()["id"] for _ in range(2))
        assert wait_for(lambda: job in stack.mapper.maps and other in stack.mapper.maps, 10)
        for seq in range(3):
            publish(session, keys.fused(job), fused(job, seq))
        assert wait_for(lambda: client.get(f"/jobs/{job}/map").json().get("frames") == 3, 10)
        fresh = client.get(f"/jobs/{job}/map").json()
        assert fresh["stale"] is False and client.get(f"/jobs/{job}/map/objects").json()["stale"] is False

        release = hold(stack.mapper.lock)
        t0 = time.monotonic()
        r = client.get(f"/jobs/{job}/map")
        waited = time.monotonic() - t0
        assert r.status_code == 200 and r.json() == {**fresh, "stale": True}, r.text
        assert 0.4 < waited < 2.0, waited                     # the kept map's shorter wait (0.5 s)
        objects = client.get(f"/jobs/{job}/map/objects")
        assert objects.status_code == 200 and objects.json()["stale"] is True
        r = client.get(f"/jobs/{other}/map")                  # never fetched: nothing kept to answer with
        assert r.status_code == 503 and r.headers["retry-after"] == "2", r.text
        assert r.json()["error"].startswith("the mapper is up but busy: it did not answer within 2 s")
        r = client.get(f"/jobs/{job}/trajectory")             # the viewer's detail routes ask afresh: busy, not gone
        assert r.status_code == 503 and r.headers["retry-after"] == "2", r.text
        assert r.json()["error"].startswith("the mapper is up but busy")
        release()
        assert client.get(f"/jobs/{job}/trajectory").json()["frames"] == 3
        assert client.get(f"/jobs/{job}/map").json()["stale"] is False

        stack.stop_mapper()
        assert wait_for(lambda: not client.app.state.maps.mapper_alive(), 10)
        r = client.get(f"/jobs/{job}/map")
        assert r.status_code == 503 and "retry-after" not in r.headers, r.text
        assert r.json() == {"field": "map", "error": "the mapper instance m1, which holds this job's map, is not up "
                                                     "(restarting? a running job is handed to another instance after "
                                                     "FUSEMAP_JOBS_OWNER_LOST seconds)"}
        r = client.get(f"/jobs/{job}/map/objects/0")
        assert r.status_code == 503 and r.json()["error"].startswith("the mapper instance m1"), r.text


def test_under_load_map_queries_to_a_busy_mapper_get_no_false_503(stack, bus):
    """Failure 8: four jobs running, map queries 8 at a time while the mapper is held busy for
    longer than a query's wait: every query of a job whose map was read before gets an answer."""
    from concurrent.futures import ThreadPoolExecutor

    import httpx

    from tests.conftest import serving

    session = bus()
    with stack.coordinator(jobs_max_active=4), serving(stack.app()) as url, \
            httpx.Client(base_url=url, timeout=30) as client:
        jobs = [client.post("/jobs", json={"source": "live"}).json()["id"] for _ in range(4)]
        assert wait_for(lambda: all(j in stack.mapper.maps for j in jobs), 10)
        for job in jobs:
            publish(session, keys.fused(job), fused(job, 0))
        assert wait_for(lambda: all(client.get(f"/jobs/{j}/map").status_code == 200 for j in jobs), 10)

        def query(i):
            r = client.get(f"/jobs/{jobs[i % 4]}/map/objects")
            return r.status_code, r.json().get("stale")

        def burst():
            with ThreadPoolExecutor(8) as pool:
                return list(pool.map(query, range(48)))

        release = hold(stack.mapper.lock)                     # busy through the whole first burst
        t0 = time.monotonic()
        held = burst()
        seconds = time.monotonic() - t0
        release()
        free = burst()
    assert [s for s, _ in held] == [200] * 48 and sum(bool(stale) for _, stale in held) >= 8, (held, seconds)
    assert [s for s, _ in free] == [200] * 48 and not any(stale for _, stale in free)


# -- end to end: the real fusion service and detector worker -----------------------------------------
def test_with_the_real_fusion_a_restarted_mapper_gets_the_lost_frames_replayed(bus_config, tmp_path):
    """The source, a real detector3d worker, the real fusion service and the mapper: the mapper
    is stopped mid-job and started again; the frames fused while it was down are re-sent, fusion
    publishes their fused messages again from its replay cache, and the job completes with every
    frame in the map."""
    from services.detector3d.main import Detector3DService
    from services.fusion.main import FusionService

    stack = Stack(bus_config, tmp_path)
    started = []
    try:
        started.append(Detector3DService(bus=bus_config, instance="d3-1"))
        fusion = FusionService(bus=bus_config, instance="fusion-1", branch_deadline=30.0)
        started.append(fusion)
        frames = 14
        with stack.api(stall_timeout=30.0) as client:
            runner = client.coordinator
            job = client.post("/jobs", json=job_body(frames)).json()["id"]
            assert wait_for(lambda: integrated(stack.mapper, job) >= 3, 60)
            stack.stop_mapper()
            down = runner.get(job).frames_fused
            assert wait_for(lambda: runner.get(job).frames_fused >= min(down + 3, frames), 60)   # lost to it
            stack.start_mapper()
            body = wait_state(client, job, timeout=90)
            assert body["state"] == "completed" and body["error"] is None, body
            f = body["frames"]
            assert f["integrated"] == f["fused"] == f["sent"] == frames and f["resent"] >= 3 and f["failed"] == 0, f
            assert fusion.metrics.get("frames_replayed_total") == f["resent"]        # none fused twice
            assert fusion.metrics.get("frames_received_total") == frames
        assert sorted(stack.mapper.maps[job].seqs) == list(range(frames))
    finally:
        for s in reversed(started):
            s.close()
        stack.close()


def test_a_restarted_fusion_fuses_every_remaining_frame_in_the_jobs_own_mode(bus_config, tmp_path, bus):
    """Issue 30, failure 2, and issue 31: fusion learned a job's mode only from its start control,
    which nobody sent again. Now the job's fusion owner lost mid-job is replaced: the coordinator
    hands the job to the instance that is up (with its mode), which fuses the rest of a `3d` job
    as `3d` with no wait, and the re-sends bring what was lost; a frame of a job nobody was
    handed reaches no fusion at all (no error, nothing counted)."""
    from services.detector3d.main import Detector3DService
    from services.fusion.main import FusionService

    stack = Stack(bus_config, tmp_path)
    session = bus()
    seen: list[tuple[int, str]] = []
    errors: list[FrameError] = []
    session.declare_subscriber(keys.ALL_JOB_FUSED, lambda s: seen.append(
        (FusedDetections.decode(payload_bytes(s)).seq, FusedDetections.decode(payload_bytes(s)).mode)))
    session.declare_subscriber(keys.ALL_JOB_ERRORS, lambda s: errors.append(FrameError.decode(payload_bytes(s))))
    started = [Detector3DService(bus=bus_config, instance="d3-1")]
    try:
        first = FusionService(bus=bus_config, instance="fusion-1", branch_deadline=30.0)
        started.append(first)
        with stack.api(stall_timeout=30.0, jobs_owner_lost=1.0) as client:
            job = client.post("/jobs", json=job_body(16)).json()["id"]
            assert client.get(f"/jobs/{job}").json()["owners"]["fusion"] == "fusion-1"
            assert wait_for(lambda: len(seen) >= 4, 60)
            first.close()                                            # its job settings are gone with it
            started.remove(first)
            second = FusionService(bus=bus_config, instance="fusion-2", branch_deadline=30.0)
            started.append(second)
            body = wait_state(client, job, timeout=120)
            assert body["state"] == "completed", body
            assert {mode for _, mode in seen} == {"3d"}, seen          # never the default mode
            assert second.metrics.get("frames_fused_total") >= 1
            assert body["owners"]["fusion"] == "fusion-2", body
            assert "wait" in body["stage_seconds_per_frame"] and body["stage_seconds_per_frame"]["wait"] < 2.0, body
            # a frame of a job nobody was handed: it reaches no fusion (no FrameError, nothing counted)
            received = second.metrics.get("frames_received_total")
            publish(session, keys.frames("made-up"), FrameMessage(
                "made-up", 0, 0.0, np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64), np.uint16),
                np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]), np.eye(4)).encode())
            assert_stays(lambda: second.metrics.get("frames_received_total") == received and not any(
                e.job == "made-up" for e in errors) and second.metrics.get("bad_messages_total", key="frames") == 0, 1.5)
    finally:
        for s in reversed(started):
            s.close()
        stack.close()

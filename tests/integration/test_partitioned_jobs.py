"""Fusion and the mapper partitioned by job, for real on one router: two instances of each (the
real services, the real 3D worker, the real source, coordinator and API). Each job is handed to
one fusion and one mapper instance, recorded with the job; its frames reach its fusion only and
its fused frames its mapper only; the API asks the owner for the map. A mapper lost mid-job
hands its jobs to the other, which starts from the lost one's saved map where it can read it and
gets the rest re-sent; a live job whose frames cannot come again ends degraded, naming them."""

from __future__ import annotations

import signal
from contextlib import ExitStack

import numpy as np
import pytest
from fastapi.testclient import TestClient

from fusemap.runtime.bridge import LiveBridge
from fusemap.runtime.bus import open_session, wait_for
from fusemap.runtime.wire import frame_message
from fusemap.sim.world import World
from services.api.app import create_app
from tests.conftest import wait_state
from tests.services import start_services


def body(frames: int, window: int = 2, source: str = "miniroom:1") -> dict:
    return {"source": source, "mode": "3d", "options": {"size": "64x48", "time": "day", "frames": frames,
                                                          "window": window}}


class Partitioned:
    """Two fusion and two mapper instances (``mappers``: their ids; none, for mappers run as
    processes of their own), a 3D worker, a source, the coordinator and the API (a TestClient)."""

    def __init__(self, bus_config, tmp_path, shared_state: bool = True, mappers=("mapper-a", "mapper-b"),
                 mapper_grace: float = 5.0):
        self.bus_config, self.stack = bus_config, ExitStack()
        s = start_services(self.stack, bus_config, tmp_path, mappers=mappers, shared_state=shared_state,
                           mapper_grace=mapper_grace)
        self.data, self.fusions, self.mappers, self.coordinator = s.data, s.fusions, s.mappers, s.coordinator
        self.client = self.stack.enter_context(TestClient(create_app(bus=bus_config, data_root=self.data)))

    def create(self, payload: dict) -> dict:
        r = self.client.post("/jobs", json=payload)
        assert r.status_code == 202, r.text
        return r.json()

    def record(self, job: str) -> dict:
        return self.coordinator.coordinator.get(job)

    def close(self) -> None:
        self.stack.close()


@pytest.fixture
def partitioned(bus_config, tmp_path):
    p = Partitioned(bus_config, tmp_path)
    yield p
    p.close()


def test_each_job_is_fused_and_mapped_by_its_owners_only(partitioned):
    p = partitioned
    jobs = [p.create(body(5))["id"] for _ in range(4)]
    for job in jobs:
        assert wait_state(p.client, job, timeout=90)["state"] == "completed"
    owners = {job: p.record(job).owners for job in jobs}
    # the least loaded instance takes each new job: two jobs each
    for role, instances in (("fusion", p.fusions), ("mapper", p.mappers)):
        assert sorted(o[role] for o in owners.values()) == sorted(list(instances) * 2), owners
    # each instance received the frames of its own jobs and no other's
    for name, fusion in p.fusions.items():
        assert fusion.metrics.get("frames_received_total") == 5 * sum(o["fusion"] == name for o in owners.values())
        assert fusion.job_settings == {}                   # the jobs ended: given up, nothing kept
    for name, mapper in p.mappers.items():
        mine = {job for job, o in owners.items() if o["mapper"] == name}
        assert set(mapper.maps) == mine
        assert mapper.metrics.get("frames_integrated_total") == 5 * len(mine)
        assert mapper.job_keys.jobs("fused") == [] and mapper.job_keys.jobs("map") == sorted(mine)
    # the API asks the owner: every job's map is there, and /health says who owns what (nothing now)
    for job in jobs:
        r = p.client.get(f"/jobs/{job}/map")
        assert r.status_code == 200 and r.json()["frames"] == 5
        detail = p.client.get(f"/jobs/{job}").json()
        assert detail["owners"] == owners[job]
    # a deleted job's map is dropped by its owner, which confirms
    gone = jobs[0]
    assert p.client.delete(f"/jobs/{gone}").status_code in (200, 204)
    owner = p.mappers[owners[gone]["mapper"]]
    assert wait_for(lambda: gone not in owner.maps and not owner.job_keys.has(gone), 10)


@pytest.mark.parametrize("shared_state", [True, False], ids=["lost-owners-state-reachable", "re-mapped-from-source"])
def test_a_mapper_lost_mid_job_hands_its_jobs_to_the_other(bus_config, tmp_path, shared_state):
    p = Partitioned(bus_config, tmp_path, shared_state=shared_state)
    try:
        jobs = [p.create(body(24, window=1))["id"] for _ in range(2)]
        mapper_of = {job: p.record(job).owners["mapper"] for job in jobs}
        assert sorted(mapper_of.values()) == ["mapper-a", "mapper-b"]
        victim_job = next(j for j in jobs if mapper_of[j] == "mapper-a")
        other_job = next(j for j in jobs if j != victim_job)
        lost = p.mappers["mapper-a"]
        assert wait_for(lambda: victim_job in lost.maps and lost.maps[victim_job].frames >= 4, 60)
        lost.close()                                         # gone mid-job (its token with it)
        for job in jobs:
            record = wait_state(p.client, job, timeout=120)
            assert record["state"] == "completed", record
        moved = p.record(victim_job)
        assert moved.owners["mapper"] == "mapper-b" and moved.former_mappers == ["mapper-a"]
        assert p.record(other_job).owners["mapper"] == "mapper-b" and p.record(other_job).former_mappers == []
        survivor = p.mappers["mapper-b"]
        assert survivor.maps[victim_job].frames == 24 and survivor.maps[other_job].frames == 24
        taken = survivor.metrics.get("maps_taken_over_total") or 0
        assert taken == (1 if shared_state else 0)
        assert p.client.get(f"/jobs/{victim_job}/map").json()["frames"] == 24
        assert p.coordinator.metrics.get("jobs_moved_total", role="mapper") == 1
    finally:
        p.close()


def test_a_live_job_whose_mapper_is_lost_ends_degraded_naming_the_frames_it_lacks(bus_config, tmp_path):
    # the lost frames never come (a live job's are not re-sent): the map completes without them
    # after the mapper's grace, 1 s here
    p = Partitioned(bus_config, tmp_path, shared_state=False, mapper_grace=1.0)
    try:
        created = p.create({"source": "live", "mode": "3d"})
        job, token = created["id"], created["bridge_token"]
        owner = p.record(job).owners["mapper"]
        frames = list(World.build("miniroom:1", 0, "day").frames(8, 64, 48))
        session = open_session(p.bus_config)
        try:
            bridge = LiveBridge(session, job, token)
            for f in frames[:4]:
                bridge.send(frame_message(job, f))
            assert wait_for(lambda: (m := p.mappers[owner].maps.get(job)) is not None and m.frames == 4, 60)
            p.mappers[owner].close()
            other = next(i for i in p.mappers if i != owner)
            assert wait_for(lambda: p.record(job).owners["mapper"] == other, 30)
            for f in frames[4:]:
                bridge.send(frame_message(job, f))
            assert wait_for(lambda: (m := p.mappers[other].maps.get(job)) is not None and m.frames == 4, 60)
            bridge.end(len(frames))
        finally:
            session.close()
        record = wait_state(p.client, job, timeout=60)
        assert record["state"] == "degraded", record
        assert "4 of 8 frames are not in the map" in record["error"] and "seqs 0-3" in record["error"], record
        assert np.array_equal(sorted(p.mappers[other].maps[job].seqs), np.arange(4, 8))
    finally:
        p.close()


def test_a_mapper_process_sigkilled_mid_job_its_jobs_complete_on_the_other(router, bus_config, tmp_path):
    """The done-when of issue 31: two mapper processes on a shared state volume; one is SIGKILLed
    mid-job (no clean close, no last save). Its job completes on the other instance, begun from
    what the killed one had saved and the rest re-sent; the other instance's own job is not
    touched (it integrates every frame once, and stays its owner)."""
    from tests.integration.test_delivery_mapper import _mapper_process, _stop

    state = str(tmp_path / "mapper" / "{instance}")            # the volume the two processes share
    procs = {i: _mapper_process(router, state, i, save_interval=0.2) for i in ("mapper-a", "mapper-b")}
    p = Partitioned(bus_config, tmp_path, mappers=())
    for proc in procs.values():
        p.stack.callback(_stop, proc)
    try:
        alive = p.coordinator.coordinator._owners["mapper"]
        assert wait_for(lambda: alive.ids("mapper") == ["mapper-a", "mapper-b"], 60)
        jobs = [p.create(body(30, window=1))["id"] for _ in range(2)]
        mapper_of = {job: p.record(job).owners["mapper"] for job in jobs}
        victim = next(j for j in jobs if mapper_of[j] == "mapper-a")
        other = next(j for j in jobs if j != victim)
        assert wait_for(lambda: (p.client.get(f"/jobs/{victim}/map").json() or {}).get("frames", 0) >= 6, 60)
        _stop(procs["mapper-a"], signal.SIGKILL)
        for job in jobs:
            record = wait_state(p.client, job, timeout=120)
            assert record["state"] == "completed" and record["frames"]["integrated"] == 30, record
        assert p.record(victim).owners["mapper"] == "mapper-b" and p.record(victim).former_mappers == ["mapper-a"]
        assert p.record(other).owners["mapper"] == "mapper-b" and p.record(other).former_mappers == []
        assert p.client.get(f"/jobs/{victim}/map").json()["frames"] == 30
        assert 'fusemap_maps_taken_over_total{instance="mapper-b",service="mapper"} 1.0' in open_metrics(
            p, "mapper", "mapper-b")                           # begun from the killed one's saved map
    finally:
        p.close()


def open_metrics(p: Partitioned, service: str, instance: str) -> list[str]:
    """The metrics lines of one service instance in another process (its metrics queryable)."""
    from fusemap.runtime.bus import payload_bytes
    from proto import keys

    session = open_session(p.bus_config)
    try:
        replies = [r for r in session.get(keys.metrics(service, instance), timeout=5) if r.ok is not None]
        return payload_bytes(replies[0].ok).decode().splitlines() if replies else []
    finally:
        session.close()

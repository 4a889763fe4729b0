"""The jobs outlive the coordinator: two coordinator lifespans on one state folder (SQLite), the
second with every job of the first; jobs that were running come back failed saying the
coordinator restarted, and their streams are cancelled. Deleting a job forgets it and has the mapper drop its map and its rows in
the mapper's database, also when the mapper was down at the time."""

from __future__ import annotations

import json
import sqlite3

import pytest

from fusemap.mapping.store import MapStore
from fusemap.runtime.bus import wait_for
from fusemap.jobs.coordinator import RESTARTED
from fusemap.jobs.errors import JobConflict, JobNotFound
from fusemap.jobs.store import JobStore
from services.mapper.main import MapperService
from tests.waiting import assert_stays
from tests.integration.test_runner_source import TINY, delivered, pipeline, wait_state  # noqa: F401  (the fixture)


def saved_maps(folder) -> set[str]:
    """The jobs with a map in the mapper's database under ``folder``."""
    db = sqlite3.connect(folder / MapStore.FILE)
    try:
        return {r[0] for r in db.execute("SELECT job FROM maps")}
    finally:
        db.close()


@pytest.fixture
def state(tmp_path, monkeypatch):
    folder = tmp_path / "jobs-state"
    monkeypatch.setenv("FUSEMAP_JOBS_STATE_DIR", str(folder))
    return folder


def test_jobs_survive_a_coordinator_restart(pipeline, state):
    with pipeline.api(stall_timeout=1.0) as client:
        done = client.post("/jobs", json=TINY).json()["id"]
        assert wait_state(client, done)["state"] == "completed"
        pipeline.fusion.paused.set()
        stalled = client.post("/jobs", json=TINY).json()["id"]
        assert wait_state(client, stalled)["state"] == "failed"
        streaming = client.post("/jobs", json={**TINY, "options": {**TINY["options"], "frames": 30}}).json()["id"]
        live = client.post("/jobs", json={"source": "live", "mode": "3d"}).json()["id"]
        assert wait_for(lambda: client.get(f"/jobs/{streaming}").json()["frames"]["sent"] == 4, 30)
        before = {j["id"]: j for j in client.get("/jobs").json()["jobs"]}
        evaluation = client.get(f"/jobs/{done}/evaluation").json()
    assert (state / "jobs.sqlite3").is_file()
    assert pipeline.source.streams[streaming].state == "streaming"         # stopping cancels nothing

    with pipeline.api() as client:                                          # again, the same state folder
        after = {j["id"]: j for j in client.get("/jobs").json()["jobs"]}
        assert list(after) == list(before) == [done, stalled, streaming, live]
        for job in (done, stalled):                                         # ended jobs: exactly as they were
            assert after[job] == before[job]
        for job in (streaming, live):
            assert before[job]["state"] == "running"
            assert after[job]["state"] == "failed" and after[job]["error"] == RESTARTED and after[job]["finished"]
            assert after[job]["frames"]["sent"] == before[job]["frames"]["sent"]
        assert after[done]["frames"] == delivered(5) and after[done]["has_ground_truth"]
        assert client.get(f"/jobs/{done}/evaluation").json() == evaluation   # the ground truth was kept too
        assert client.get(f"/jobs/{done}/map").json()["complete"]             # the map is still the mapper's
        assert wait_for(lambda: pipeline.source.streams[streaming].state == "cancelled", 10)   # its stream stopped
        assert client.post(f"/jobs/{streaming}/cancel").status_code == 409
    pipeline.fusion.paused.clear()


def test_delete_forgets_the_job_and_the_mapper_drops_its_map(pipeline, state):
    with pipeline.api() as client:
        runner = client.coordinator
        job = client.post("/jobs", json=TINY).json()["id"]
        assert wait_state(client, job)["state"] == "completed"
        assert job in saved_maps(pipeline.tmp / "mapper") and job in pipeline.mapper.maps
        pipeline.fusion.paused.set()
        running = client.post("/jobs", json={**TINY, "options": {**TINY["options"], "frames": 30}}).json()["id"]
        with pytest.raises(JobConflict, match="running"):                 # refused while it runs: cancel first
            runner.delete(running)
        assert runner.delete(job).id == job
        assert client.get(f"/jobs/{job}").status_code == 404
        assert job not in [j["id"] for j in client.get("/jobs").json()["jobs"]]
        assert wait_for(lambda: job not in pipeline.mapper.maps and job not in saved_maps(pipeline.tmp / "mapper"), 10)
        with pytest.raises(JobNotFound):
            runner.delete(job)
        client.post(f"/jobs/{running}/cancel")
        assert wait_state(client, running)["state"] == "cancelled"
        pipeline.fusion.paused.clear()
    with pipeline.api() as client:                                          # still gone after a restart
        assert client.get(f"/jobs/{job}").status_code == 404
        assert client.get(f"/jobs/{running}").json()["state"] == "cancelled"


def test_a_deletion_reaches_a_mapper_that_was_down(pipeline, state, bus_config):
    with pipeline.api() as client:
        job = client.post("/jobs", json=TINY).json()["id"]
        assert wait_state(client, job)["state"] == "completed"
        pipeline.mapper.close()
        client.coordinator.delete(job)
        # what is tested is that the deletion waits: nobody is there to drop the map, and the
        # coordinator keeps the deletion, for the job's mapper m1, to send again (watched for a second)
        assert_stays(lambda: job in saved_maps(pipeline.tmp / "mapper")
                     and client.coordinator.store.pending_deletions() == [(job, ["m1"])], 1.0, interval=0.1,
                     what="the map kept and its deletion pending while no mapper is up")
    assert JobStore(state).pending_deletions() == [(job, ["m1"])]
    with pipeline.api() as client:                                          # a later coordinator sends it again
        # to the job's mapper, back under its own instance id (a StatefulSet's, fusemap up's)
        pipeline.mapper = MapperService(bus=bus_config, state_dir=pipeline.tmp / "mapper", instance="m1")
        try:
            assert job in pipeline.mapper.maps                             # the mapper loaded it back
            assert wait_for(lambda: job not in saved_maps(pipeline.tmp / "mapper") and job not in pipeline.mapper.maps, 15)
            assert wait_for(lambda: client.coordinator.store.pending_deletions() == [], 15)
        finally:
            pipeline.mapper.close()


def test_the_store_skips_a_damaged_row_and_refuses_a_newer_schema(tmp_path):
    store = JobStore(tmp_path)
    store.put({"id": "a", "created": 1.0, "source": "x"})
    store.close()
    db = sqlite3.connect(tmp_path / JobStore.FILE)
    db.execute("INSERT INTO jobs VALUES ('b', 2.0, '{broken')")
    db.commit()
    assert [r["id"] for r in JobStore(tmp_path).load()] == ["a"]
    db.execute("PRAGMA user_version = 99")
    db.commit()
    db.close()
    with pytest.raises(RuntimeError, match="newer FuseMap"):
        JobStore(tmp_path)
    assert json.loads(sqlite3.connect(tmp_path / JobStore.FILE).execute("SELECT record FROM jobs").fetchone()[0])["id"] == "a"

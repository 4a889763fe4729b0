"""A job store that cannot be written (issue 30): POST /jobs answered 500 but left a ghost
`queued` job holding a slot, and DELETE answered 500 yet forgot the job until the next restart.
Now a POST answers 503 and leaves nothing behind (no job, no slot, no start control, no stream),
and a DELETE is all or nothing. The store is made unwritable as a root process can be kept from
writing it too: another connection holds SQLite's write lock (chmod does not stop root)."""

from __future__ import annotations

import sqlite3
from contextlib import contextmanager

from fastapi.testclient import TestClient

from fusemap.jobs.store import JobStore
from proto import Control, keys
from services.api.app import create_app
from services.coordinator.main import CoordinatorService
from tests.integration.test_runner_source import TINY, pipeline  # noqa: F401  (the fixture)
from tests.waiting import assert_stays

STORE_WAIT = 0.3          # seconds the coordinator's store waits for SQLite's lock


@contextmanager
def store_locked(folder):
    """Another connection holds the job store's write lock for the block."""
    db = sqlite3.connect(folder / JobStore.FILE, isolation_level=None)
    db.execute("BEGIN EXCLUSIVE")
    try:
        yield
    finally:
        db.execute("ROLLBACK")
        db.close()


def _starts(session) -> list[str]:
    """The jobs whose start control is published from now on (a list that fills)."""
    seen: list[str] = []
    session.declare_subscriber(keys.ALL_JOB_LIFECYCLE, lambda s: seen.append(
        Control.decode(s.payload.to_bytes()).job) if Control.decode(s.payload.to_bytes()).action == "start" else None)
    return seen


def test_a_job_store_that_cannot_be_written_changes_nothing(pipeline, bus_config, bus, tmp_path):
    folder = tmp_path / "jobs"
    service = CoordinatorService(bus=bus_config, jobs_state_dir=folder, jobs_max_active=2, store_timeout=STORE_WAIT)
    try:
        with TestClient(create_app(bus=bus_config, data_root=pipeline.data)) as client:
            live = client.post("/jobs", json={"source": "live"}).json()["id"]
            starts = _starts(bus())
            with store_locked(folder):
                for body in ({"source": "live"}, TINY):
                    r = client.post("/jobs", json=body)
                    assert r.status_code == 503 and r.json()["field"] == "jobs", r.text
                    assert "the job store cannot be written" in r.json()["error"] and r.headers["Retry-After"]
                assert [j["id"] for j in client.get("/jobs").json()["jobs"]] == [live]
                assert_stays(lambda: starts == [] and pipeline.source.streams == {}, 1.0,
                             what=lambda: f"no start control, no stream: {starts}, {list(pipeline.source.streams)}")
                assert client.post(f"/jobs/{live}/cancel").status_code == 202
            # no slot is held by what was refused: two jobs may run (the cap), and they do
            assert [client.post("/jobs", json={"source": "live"}).status_code for _ in range(3)] == [202, 202, 429]

            assert client.get(f"/jobs/{live}").json()["state"] == "cancelled"
            with store_locked(folder):
                r = client.delete(f"/jobs/{live}")
                assert r.status_code == 503 and "the job store cannot be written" in r.json()["error"], r.text
                assert client.get(f"/jobs/{live}").status_code == 200      # not forgotten
            assert client.delete(f"/jobs/{live}").status_code == 204
            assert client.get(f"/jobs/{live}").status_code == 404
    finally:
        service.close()
    again = JobStore(folder)                                                # and on disk, as answered
    try:
        assert live not in {r["id"] for r in again.load()} and len(again.load()) == 2
    finally:
        again.close()

"""The jobs on disk (fusemap/jobs/store.py): rows put, loaded oldest first and deleted; the
deletions the mapper has not confirmed; a damaged row skipped and logged; a file from a newer
FuseMap refused."""

from __future__ import annotations

import logging
import sqlite3

import pytest

from fusemap.jobs.model import Job, JobState, SourceKind, job_from_record, job_record
from fusemap.jobs.store import JobStore


def record(job_id: str, created: float, **fields) -> dict:
    return job_record(Job(id=job_id, source="office:2", source_kind=SourceKind.SYNTHETIC, mode="fused",
                          options={}, created=created, **fields))


@pytest.fixture
def store(tmp_path):
    s = JobStore(tmp_path / "state")
    yield s
    s.close()


def test_jobs_put_load_oldest_first_and_survive_a_reopen(tmp_path, store):
    store.put(record("b", 20.0))
    store.put(record("a", 10.0, state=JobState.DEGRADED, missing_seqs={4, 5, 9}))
    store.put(record("c", 30.0))
    assert [r["id"] for r in store.load()] == ["a", "b", "c"]
    store.close()
    again = JobStore(tmp_path / "state")
    try:
        loaded = again.load()
        assert [r["id"] for r in loaded] == ["a", "b", "c"]
        job = job_from_record(loaded[0])
        assert (job.state, job.missing_seqs) == (JobState.DEGRADED, {4, 5, 9})
    finally:
        again.close()
    assert (tmp_path / "state" / "jobs.sqlite3").is_file()


def test_a_put_replaces_the_jobs_row(store):
    store.put(record("a", 10.0))
    store.put(record("a", 10.0, state=JobState.RUNNING, frames_sent=7))
    assert [(r["id"], r["state"], r["frames_sent"]) for r in store.load()] == [("a", "running", 7)]


def test_a_deletion_waits_until_every_mapper_that_held_the_map_confirms_it(store):
    for job_id, created in (("a", 10.0), ("b", 20.0), ("c", 30.0)):
        store.put(record(job_id, created))
    store.delete("b", ["mapper-2", "mapper-1"])     # its owner and the one it moved away from
    store.delete("a", ["mapper-1"])
    assert [r["id"] for r in store.load()] == ["c"]
    assert store.pending_deletions() == [("b", ["mapper-1", "mapper-2"]), ("a", ["mapper-1"])]   # as deleted
    store.deletion_done("b", ["mapper-2"])         # mapper-1 confirmed
    assert store.pending_deletions() == [("b", ["mapper-2"]), ("a", ["mapper-1"])]
    store.deletion_done("b")
    store.deletion_done("a")
    store.deletion_done("never")                      # nothing to confirm: nothing happens
    assert store.pending_deletions() == []


def test_a_deletion_from_before_jobs_were_partitioned_is_confirmed_by_any_mapper(tmp_path):
    import sqlite3

    from fusemap.jobs.store import JobStore

    folder = tmp_path / "old"
    folder.mkdir()
    db = sqlite3.connect(folder / JobStore.FILE)      # the table as it was: no mappers column
    db.execute("CREATE TABLE deleted (id TEXT PRIMARY KEY, at REAL NOT NULL)")
    db.execute("INSERT INTO deleted (id, at) VALUES ('old', 1.0)")
    db.commit()
    db.close()
    store = JobStore(folder)
    try:
        assert store.pending_deletions() == [("old", None)]
        store.delete("new", ["mapper-1"])
        assert store.pending_deletions() == [("old", None), ("new", ["mapper-1"])]
    finally:
        store.close()


def test_a_damaged_row_is_logged_and_skipped(tmp_path, store, caplog):
    store.put(record("a", 10.0))
    store.put(record("d", 40.0))
    db = sqlite3.connect(store.path)
    db.execute("INSERT INTO jobs (id, created, record) VALUES ('b', 20.0, '{\"id\": \"b\", ')")
    db.execute("INSERT INTO jobs (id, created, record) VALUES ('c', 30.0, '[1, 2]')")
    db.commit()
    db.close()
    with caplog.at_level(logging.ERROR, logger="fusemap.jobs.store"):
        assert [r["id"] for r in store.load()] == ["a", "d"]
    damaged = [(r.getMessage(), r.fields["job"]) for r in caplog.records]
    assert damaged == [("could not load job", "b"), ("could not load job", "c")]
    assert caplog.records[1].fields["error"] == "not a JSON object"


def test_a_file_of_a_newer_schema_is_refused_naming_it(tmp_path):
    folder = tmp_path / "state"
    folder.mkdir()
    path = folder / "jobs.sqlite3"
    db = sqlite3.connect(path)
    db.execute(f"PRAGMA user_version = {JobStore.SCHEMA + 1}")
    db.close()
    with pytest.raises(RuntimeError) as refused:
        JobStore(folder)
    assert str(refused.value) == f"{path} was written by a newer FuseMap (schema {JobStore.SCHEMA + 1})"


def test_the_folder_is_made_and_the_schema_written(tmp_path):
    s = JobStore(tmp_path / "a" / "b")
    s.close()
    db = sqlite3.connect(tmp_path / "a" / "b" / "jobs.sqlite3")
    assert db.execute("PRAGMA user_version").fetchone()[0] == JobStore.SCHEMA == 1
    db.close()

"""A job's record (fusemap/jobs/model.py): its one JSON form and back, seq sets as ranges, the
states that have ended, and records written by the old runner still loading."""

from __future__ import annotations

import json

import pytest

from fusemap.jobs.model import ENDED_STATES, Job, JobState, SourceKind, job_from_record, job_record


def degraded_job() -> Job:
    return Job(id="j-1", source="office:2", source_kind=SourceKind.SYNTHETIC, mode="fused+propsel",
               options={"frames": 30, "fusion": {"min_score": 0.4}}, state=JobState.DEGRADED, created=100.0,
               started=101.0, finished=130.5, frames_total=30, frames_sent=30, frames_fused=27, frames_failed=1,
               failed_seqs={3}, frame_error="fusion: depth image is empty", frames_integrated=27, frames_resent=4,
               missing_seqs={7, 8, 20}, stage_seconds={"fusion": 1.5}, late_branches={"detector3d": 2},
               error="3 of 30 frames are not in the map", ground_truth={"objects": [{"class": "chair"}]},
               source_instance="source-1", source_state="ended")


def test_a_record_is_json_with_seq_sets_as_ranges_and_loads_back_the_same_job():
    job = degraded_job()
    record = job_record(job)
    assert record["failed_seqs"] == [[3, 3]]
    assert record["missing_seqs"] == [[7, 8], [20, 20]]
    assert (record["state"], record["source_kind"], record["has_ground_truth"]) == ("degraded", "synthetic", True)
    assert job_from_record(json.loads(json.dumps(record))) == job


def test_a_record_is_a_copy_of_the_jobs_dicts():
    job = degraded_job()
    record = job_record(job)
    record["options"]["frames"] = 1
    record["stage_seconds"]["fusion"] = 0.0
    assert (job.options["frames"], job.stage_seconds["fusion"]) == (30, 1.5)


def test_a_summary_leaves_the_ground_truth_out_and_says_there_is_one():
    record = job_record(degraded_job(), ground_truth=False)
    assert (record["ground_truth"], record["has_ground_truth"]) == (None, True)
    assert job_from_record(record).ground_truth == {}
    none = job_record(Job(id="j-2", source="live", source_kind=SourceKind.LIVE, mode="3d", options={}),
                      ground_truth=False)
    assert (none["ground_truth"], none["has_ground_truth"]) == (None, False)
    assert job_from_record(none).ground_truth is None


def test_an_old_record_with_fields_no_longer_kept_loads():
    old = {"id": "j-0", "source": "recordings/desk", "source_kind": "sequence", "mode": "fused", "options": {},
           "state": "completed", "created": 50.0, "started": 51.0, "finished": 60.0, "frames_total": 10,
           "frames_sent": 10, "frames_fused": 10, "frames_failed": 0, "failed_seqs": [], "frame_error": None,
           "frames_integrated": 10, "frames_resent": 0, "missing_seqs": [], "missing_unknown": 0,
           "stage_seconds": {}, "late_branches": {}, "error": None, "ground_truth": None,
           "sequence_path": "/data/recordings/desk", "source_instance": "source-1", "source_state": "ended"}
    job = job_from_record(old)
    assert (job.id, job.state, job.source_kind, job.frames_integrated) == ("j-0", JobState.COMPLETED,
                                                                         SourceKind.SEQUENCE, 10)
    assert (job.failed_seqs, job.missing_seqs) == (set(), set())
    assert not hasattr(job, "sequence_path")


def test_a_record_without_a_state_is_queued():
    job = job_from_record({"id": "j-3", "source": "live", "source_kind": "live", "mode": "3d", "options": {}})
    assert (job.state, job.frames_sent, job.failed_seqs) == (JobState.QUEUED, 0, set())


@pytest.mark.parametrize("state,ended", [
    (JobState.QUEUED, False), (JobState.RUNNING, False), (JobState.COMPLETED, True), (JobState.DEGRADED, True),
    (JobState.FAILED, True), (JobState.CANCELLED, True),
])
def test_which_states_have_ended_and_which_count_as_active(state, ended):
    assert state.ended is ended
    assert state.active is (not ended)
    job = Job(id="j", source="office:2", source_kind=SourceKind.SYNTHETIC, mode="3d", options={}, state=state)
    assert job.ended is ended


def test_the_ended_states_and_the_wire_values():
    assert ENDED_STATES == (JobState.COMPLETED, JobState.DEGRADED, JobState.FAILED, JobState.CANCELLED)
    assert [s.value for s in JobState] == ["queued", "running", "completed", "degraded", "failed", "cancelled"]
    assert JobState("degraded") is JobState.DEGRADED and JobState.DEGRADED == "degraded"

"""A small soak (bench/bench_soak.py, its main run in-process) on the stack the real ``fusemap up``
starts with two fusion and two mapper instances (``--scale``: the jobs partitioned over them):
jobs run while the fusion and mapper instances, the 3D detector and the router are SIGKILLed
every few seconds and a lying peer (real ``bridge``, ``api`` and ``source`` credentials) puts forged controls and
out-of-range frames for the running jobs; no frame is lost silently (a failure is reported as a
degraded or failed job with its error), every job ends, no job is cancelled, the kills happened
and the supervisor started every killed process again. With the liar and no kills, every job
completes with all its frames: a lie changes no job's result, and the services' refusal counters
show the lies were seen; the frames of made-up jobs reach no one (no instance owns such a job)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import bench_soak  # noqa: E402


def test_a_small_soak_loses_no_frame_silently_and_every_killed_process_comes_back(tmp_path, capsys):
    out = tmp_path / "soak.json"
    code = bench_soak.main(["--jobs", "4", "--frames", "12", "--size", "64x48", "--concurrent", "2",
                            "--targets", "mapper", "fusion", "detector3d", "router", "--kill-every", "2", "4",
                            "--scale", "fusion=2", "--scale", "mapper=2",
                            "--min-kills", "3", "--seed", "1", "--sample-every", "1", "--job-timeout", "150",
                            "--dir", str(tmp_path / "stack"), "--json", str(out), "--plot", str(tmp_path / "soak.png"),
                            "--env", "FUSEMAP_JOB_STALL_TIMEOUT=20", "--env", "FUSEMAP_MAPPER_GRACE=10",
                            "--liars", "1", "--lie-every", "0.3", "0.8"])
    printed = capsys.readouterr().out
    print(printed)
    r = json.loads(out.read_text())
    assert code == 0, printed
    assert r["lost_silently"] == 0 and not r["lost_silently_jobs"], r["lost_silently_jobs"]
    assert r["jobs"] >= 4 and not r["not_ended"], r["by_state"]
    assert set(r["by_state"]) <= {"completed", "degraded", "failed"}, r["by_state"]
    for job in r["jobs_detail"]:            # each job accounted for: what its map lacks is said
        # a job that failed before its source knew the sequence's length has no frame total
        lacks = max(job["frames"]["total"] or 0, job["frames"]["sent"] or 0) - (job["map_frames"] or 0)
        if job["state"] == "completed":
            assert lacks == 0 and job["map_complete"], job
        elif job["state"] == "degraded":
            assert job["frames"]["missing"] + job["frames"]["failed"] >= lacks > 0 and job["error"], job
        else:
            assert job["error"], job
    assert r["kills"] >= 3 and set(r["kills_by_service"]) <= {"mapper", "fusion", "detector3d", "router"}, r["kill_times"]
    # two instances of each: both ran, and the jobs were spread over them
    assert {"fusion-1", "fusion-2", "mapper-1", "mapper-2"} <= set(r["restarts"]), r["restarts"]
    for role in ("fusion", "mapper"):
        assert set(r["jobs_by_owner"][role]) == {f"{role}-1", f"{role}-2"}, r["jobs_by_owner"]
    assert r["all_restarted"], r["restarts"]
    for process, n in r["kills_by_process"].items():
        assert r["restarts"][process] >= n, (process, n, r["restarts"])
    assert len(r["samples"]) >= 3 and r["rss_mb"]["mapper-1"]["max"] > 20, r["rss_mb"]
    assert r["state_bytes"]["mapper"]["end"] > 0 and r["state_bytes"]["coordinator"]["end"] > 0, r["state_bytes"]
    assert (tmp_path / "soak.png").stat().st_size > 5000
    assert "frames lost SILENTLY: 0" in printed and "machine:" in printed
    assert sum(r["lies"]["by_kind"].values()) >= 5 and not r["changed_by_lies"], r["lies"]


def test_a_lying_peer_changes_no_jobs_result_and_every_lie_is_refused(tmp_path, capsys):
    out = tmp_path / "soak.json"
    code = bench_soak.main(["--jobs", "3", "--frames", "80", "--size", "64x48", "--concurrent", "2",
                            "--targets", "--liars", "1", "--lie-every", "0.1", "0.2", "--seed", "2",
                            "--job-timeout", "120", "--dir", str(tmp_path / "stack"), "--json", str(out)])
    printed = capsys.readouterr().out
    print(printed)
    r = json.loads(out.read_text())
    assert code == 0, printed
    assert r["kills"] == 0 and r["by_state"] == {"completed": 3}, r["by_state"]
    for job in r["jobs_detail"]:            # all its frames, each one fused and in the map
        f = job["frames"]
        assert (f["total"], f["sent"], f["fused"], job["map_frames"], job["map_complete"]) == (80, 80, 80, 80, True), job
        assert f["missing"] == f["failed"] == 0, job
    assert r["lost_silently"] == 0 and not r["changed_by_lies"], r["changed_by_lies"]
    lies = r["lies"]
    assert set(lies["by_kind"]) == set(bench_soak.LIES), lies
    assert min(lies["by_kind"].values()) >= 2, lies["by_kind"]
    assert set(lies["by_role"]) == set(bench_soak.LIAR_ROLES), lies["by_role"]
    # a frame of a made-up job reaches no one: no fusion instance owns the job, so none subscribes
    # its frames key; no FrameError came (and no counter below moved for one)
    unknown = lies["unknown_job_frames"]
    assert unknown["sent"] >= 1 and unknown["answered"] == 0, unknown
    # every lie the router let through was refused and counted, by reason and key (nothing killed:
    # no counter started again); the rest the router dropped (lifecycle, fused: not these roles' keys)
    through, refused = lies["reached_services"], r["refusals"]
    assert through["eos-lifecycle"] == through["cancel-lifecycle"] == through["delete-lifecycle"] == 0, through
    assert through["fused-seq-2^63"] == 0, through
    not_live = through["eos-no-token"] + through["eos-wrong-token"] + through["eos-short"]
    malformed = through["eos-count-2^63"] + through["cancel-control"] + through["delete-control"] + through["control-other-job"]
    assert not_live > 0 and malformed > 0 and through["frame-seq-2^63"] > 0, through
    # a control lie on a job that ended just before it (the liar's list of running jobs is up to
    # 0.5 s old) is refused as "unknown" (no such job running) rather than "not-live"
    controls = refused["controls_refused_total"]["coordinator"]
    assert set(controls) <= {"not-live", "malformed", "unknown"} and controls["malformed"] == malformed, refused
    assert controls["not-live"] >= 1 and controls["not-live"] + controls.get("unknown", 0) == not_live, refused
    # a frame lie reaches its job's owner fusion while the job runs (one put just as the job ended,
    # from the liar's list of running jobs up to 0.5 s old, reaches no one): refused and counted
    bad = refused["bad_messages_total"]
    assert set(bad) == {"fusion"} and set(bad["fusion"]) == {"frames"}, refused
    assert 0 < bad["fusion"]["frames"] <= through["frame-seq-2^63"], (refused, through)
    # no frame failed: the made-up jobs' frames reached no one
    assert sum(n for by in refused["frame_errors_total"].values() for n in by.values()) == 0, refused
    # frames without their job's token: dropped by the job's owner and counted, never fused (the
    # same as above for one put just as its job ended)
    wrong = refused["frames_refused_total"]
    assert set(wrong) == {"fusion"} and 0 < wrong["fusion"]["frames"] <= through["frame-wrong-token"], (refused, through)
    assert "lies sent:" in printed and "refused (services' counters):" in printed

"""A small soak (bench/bench_soak.py, its main run in-process) on the stack the real ``fusemap up``
starts: jobs run while the mapper, the 3D detector and the router are SIGKILLed every few seconds;
no frame is lost silently (a failure is reported as a degraded or failed job with its error),
every job ends, the kills happened and the supervisor started every killed process again."""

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
                            "--targets", "mapper", "detector3d", "router", "--kill-every", "2", "4",
                            "--min-kills", "3", "--seed", "1", "--sample-every", "1", "--job-timeout", "150",
                            "--dir", str(tmp_path / "stack"), "--json", str(out), "--plot", str(tmp_path / "soak.png"),
                            "--env", "FUSEMAP_JOB_STALL_TIMEOUT=20", "--env", "FUSEMAP_MAPPER_GRACE=10"])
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
    assert r["kills"] >= 3 and set(r["kills_by_service"]) <= {"mapper", "detector3d", "router"}, r["kill_times"]
    assert r["all_restarted"], r["restarts"]
    for process, n in r["kills_by_process"].items():
        assert r["restarts"][process] >= n, (process, n, r["restarts"])
    assert len(r["samples"]) >= 3 and r["rss_mb"]["mapper-1"]["max"] > 20, r["rss_mb"]
    assert r["state_bytes"]["mapper"]["end"] > 0 and r["state_bytes"]["coordinator"]["end"] > 0, r["state_bytes"]
    assert (tmp_path / "soak.png").stat().st_size > 5000
    assert "frames lost SILENTLY: 0" in printed and "machine:" in printed

"""bench/bench_partition.py, small (its main run in-process): a real router, source, coordinator,
detector stand-ins and one, then two, real fusion and mapper instances, each its own process.
Every job completes, the coordinator spreads the jobs evenly over the instances, each instance's
own counters show it fused (mapped) the frames of its jobs and no other's, the report prints the
machine and the ratio, and no process it started is left running."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import bench_partition  # noqa: E402


def running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:                                    # a zombie not reaped yet is not running
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_partitioned_instances_each_fuse_and_map_their_own_jobs_only(tmp_path, capsys):
    out = tmp_path / "partition.json"
    code = bench_partition.main(["--instances", "1", "2", "--jobs", "4", "--frames", "8", "--delay", "0.05",
                                 "--workers", "2", "--workers-per-process", "2", "--worker-threads", "4",
                                 "--no-warmup", "--dir", str(tmp_path / "run"), "--json", str(out)])
    printed = capsys.readouterr().out
    print(printed)
    assert code == 0, printed
    r = json.loads(out.read_text())
    assert [x["instances"] for x in r["rounds"]] == [1, 2]
    for rnd in r["rounds"]:
        assert not rnd["not_completed"] and set(rnd["states"].values()) == {"completed"}, rnd["states"]
        assert not rnd["mismatches"], rnd["mismatches"]
        # least loaded first: the four jobs evenly over the instances, of each service
        for role in ("fusion", "mapper"):
            assert sorted(rnd["jobs_per_instance"][role].values()) == [4 // rnd["instances"]] * rnd["instances"], rnd
            assert sum(rnd["counters"][role].values()) == 4 * 8, rnd["counters"]
            for instance, frames in rnd["counters"][role].items():
                owned = [j for j, o in rnd["owners"].items() if o[role] == instance]
                assert frames == 8 * len(owned), (role, instance, frames, owned)
        assert rnd["frames_per_s"] > 0 and rnd["frames"] == 32
        assert sum(sum(v.values()) for v in rnd["workers_answered"].values()) == 2 * 32
    assert r["owned_once"] and "2" in r["ratios"]
    assert "machine:" in printed and "2 vs 1 instance:" in printed
    assert "each job fused and mapped by one instance only" in printed and ": yes" in printed
    assert len(r["processes"]) == 1 + 2 + 2 + (1 + 1) + (2 + 2) and not [n for n, pid in r["processes"].items() if running(pid)]

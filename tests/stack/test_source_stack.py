"""The source service in the real stack (docker-compose.yml's commands as local processes): the
running API process never loads open3d while the source process renders and reads with it; a
real TUM RGB-D sample runs through a job with the real detectors; killing the API mid-job stops
no job; killing the coordinator mid-job loses no job (the running one comes back failed, saying
the coordinator restarted); killing the source mid-job fails that job with the reason."""

from __future__ import annotations

import shutil
import signal
from pathlib import Path

import httpx
import pytest

from fusemap.mapping.store import MapStore

from fusemap.runtime.bus import wait_for
from fusemap.jobs.coordinator import RESTARTED
from tests.conftest import real_tum_samples, wait_state
from tests.stack.conftest import started_stack

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]
TUM = real_tum_samples()
SMALL = {"source": "miniroom:5", "mode": "3d", "options": {"frames": 6, "size": "160x120", "time": "day"}}


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    root = tmp_path_factory.mktemp("stack")
    for sample in TUM:                       # the data volume of `fusemap up`, as the source service sees it
        shutil.copytree(sample, root / "volumes" / "data" / "samples" / sample.name)
    # a killed source fails its job after 5 s (FUSEMAP_JOB_SOURCE_LOST), not the default 15
    with started_stack(root, scale={"detector2d": 1}, FUSEMAP_JOB_STALL_TIMEOUT="120",
                       FUSEMAP_JOB_SOURCE_LOST="5") as s:
        yield s



def run(api, body, timeout=300):
    r = api.post("/jobs", json=body)
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    return job, wait_state(api, job, timeout=timeout)


def loaded_libraries(pid: int) -> str:
    return Path(f"/proc/{pid}/maps").read_text()


def test_the_api_process_has_no_open3d_and_the_source_process_does(stack, api):
    job, state = run(api, SMALL)
    assert state["state"] == "completed" and {k: state["frames"][k] for k in ("total", "sent", "fused", "integrated", "failed", "resent")} == \
        {"total": 6, "sent": 6, "fused": 6, "integrated": 6, "failed": 0, "resent": 0}, state
    assert "open3d" not in loaded_libraries(stack.procs["api-1"].pid)
    assert "open3d" in loaded_libraries(stack.procs["source-1"].pid)    # the check would see it
    assert "source" in api.get("/health").json()["services"]
    assert (stack.root / "volumes" / "data" / "cache" / "synthetic").is_dir()


@pytest.mark.skipif(not TUM, reason="no real TUM RGB-D sample under tests/data/tum_*")
def test_a_real_tum_sample_runs_through_a_job(api):
    for sample in TUM:
        n = len([ln for ln in (sample / "rgb.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")])
        job, state = run(api, {"source": f"samples/{sample.name}", "mode": "fused+propsel"})
        assert state["state"] == "completed", state
        assert state["kind"] == "sequence" and {k: state["frames"][k] for k in ("total", "sent", "fused", "integrated")} == \
            {"total": n, "sent": n, "fused": n, "integrated": n}
        assert {"detector2d", "detector3d", "fuse"} <= set(state["stage_seconds_per_frame"])
        m = api.get(f"/jobs/{job}/map").json()
        assert m["complete"] and m["frames"] == n
        print(sample.name, "objects", [(o["class"], round(o["probability"], 2)) for o in
                                       api.get(f"/jobs/{job}/map/objects").json()["objects"]])


def _answers(api) -> bool:
    try:
        return api.get("/jobs").status_code == 200
    except httpx.TransportError:
        return False


def test_killing_the_api_mid_job_stops_no_job(stack, api):
    """The API holds no job: killed and started again mid-job, it finds the job still running
    and the job completes with every frame."""
    running = api.post("/jobs", json={**SMALL, "options": {**SMALL["options"], "frames": 30}}).json()["id"]
    assert wait_for(lambda: api.get(f"/jobs/{running}").json()["frames"]["fused"] >= 2, 120)
    stack.kill("api-1", signal.SIGKILL)
    stack.start_process("api-1")
    assert wait_for(lambda: _answers(api), 60)
    state = wait_state(api, running, timeout=300)
    assert state["state"] == "completed" and state["frames"]["integrated"] == 30 and state["error"] is None, state


def test_killing_the_coordinator_mid_job_loses_no_job(stack, api):
    done, _ = run(api, SMALL)
    running = api.post("/jobs", json={**SMALL, "options": {**SMALL["options"], "frames": 60}}).json()["id"]
    assert wait_for(lambda: api.get(f"/jobs/{running}").json()["frames"]["fused"] >= 2, 120)
    before = api.get(f"/jobs/{done}").json()
    stack.kill("coordinator-1", signal.SIGKILL)
    stack.start_process("coordinator-1")
    assert wait_for(lambda: _answers(api), 60)
    after = {j["id"]: j for j in api.get("/jobs").json()["jobs"]}
    assert after[done] == {k: v for k, v in before.items() if k != "workers"}
    assert after[running]["state"] == "failed" and after[running]["error"] == RESTARTED
    assert api.get(f"/jobs/{done}/evaluation").status_code == 200
    store_file = stack.root / "volumes" / "mapper-state" / "mapper" / "mapper-1" / MapStore.FILE   # its instance's

    def stored() -> list[str]:
        store = MapStore.open(store_file)
        try:
            return store.jobs()
        finally:
            store.close()

    assert store_file.is_file() and done in stored()
    assert api.delete(f"/jobs/{done}").status_code == 204               # and deleting it drops its map
    assert api.get(f"/jobs/{done}").status_code == 404
    assert wait_for(lambda: done not in stored(), 20)


def test_killing_the_source_mid_job_fails_the_job_with_the_reason(stack, api):
    job = api.post("/jobs", json={**SMALL, "options": {**SMALL["options"], "frames": 60}}).json()["id"]
    assert wait_for(lambda: api.get(f"/jobs/{job}").json()["frames"]["fused"] >= 2, 120)
    stack.kill("source-1", signal.SIGKILL)
    assert wait_for(lambda: api.get(f"/jobs/{job}").json()["state"] == "failed", 30)
    assert "source service source-1 stopped" in api.get(f"/jobs/{job}").json()["error"]
    stack.start_process("source-1")
    assert wait_for(lambda: "source" in api.get("/health").json()["services"], 60)
    _, state = run(api, SMALL)                                          # and the next job runs again
    assert state["state"] == "completed", state

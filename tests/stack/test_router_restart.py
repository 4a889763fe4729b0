"""The router SIGKILLed mid-job on the stack the real ``fusemap up`` starts (issue 12): the
supervisor starts it again, every service's zenoh client reconnects to it, and the job still
ends honestly: ``completed`` with every frame the source sent in its map (what the router lost on
the way re-sent by the delivery protocol), or ``degraded`` naming the seqs its map lacks — never
``completed`` with fewer. ``/health`` is back (every service and worker present again); how long
that took is printed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import httpx
import pytest

from fusemap.runtime.bus import wait_for
from fusemap.runtime.process_table import pid_alive, read_state
from tests.conftest import free_port

pytestmark = pytest.mark.slow
JOB = {"source": "office:5", "mode": "fused+propsel", "options": {"frames": 30, "size": "160x120", "seed": 3}}
ENDED = ("completed", "degraded", "failed", "cancelled")


def fusemap(*argv: str, timeout: float = 120, **env: str) -> subprocess.CompletedProcess:
    """The real ``fusemap`` command line, as a subprocess."""
    return subprocess.run([sys.executable, "-m", "fusemap", *argv], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **env})


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """``fusemap up`` on free ports: (its folder, the API's URL)."""
    root = tmp_path_factory.mktemp("router-restart")
    router, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    up = fusemap("up", "--dir", str(root), "--router", router, "--api-port", str(port), "--timeout", "180",
                 timeout=240, FUSEMAP_MAPPER_GRACE="20", FUSEMAP_JOB_STALL_TIMEOUT="120")
    assert up.returncode == 0 and "FuseMap is up" in up.stdout, (up.stdout, up.stderr)
    try:
        yield root, f"http://127.0.0.1:{port}"
    finally:
        fusemap("down", "--dir", str(root))


def healthy(api: httpx.Client) -> bool:
    """Whether ``/health`` says ok: every core service and every detector worker present."""
    try:
        r = api.get("/health", timeout=5)
    except httpx.HTTPError:
        return False
    h = r.json()
    return r.status_code == 200 and h["status"] == "ok" and h["workers"] == {"detector2d": 2, "detector3d": 1}


def test_a_router_killed_mid_job_is_restarted_and_the_job_ends_without_losing_a_frame_silently(stack):
    root, url = stack
    with httpx.Client(base_url=url, timeout=30) as api:
        assert healthy(api), api.get("/health").text
        job = api.post("/jobs", json=JOB)
        assert job.status_code == 202, job.text
        job = job.json()["id"]
        assert wait_for(lambda: api.get(f"/jobs/{job}").json()["frames"]["sent"] >= 6, 120, 0.1), \
            api.get(f"/jobs/{job}").json()
        before = api.get(f"/jobs/{job}").json()
        assert before["state"] == "running" and before["frames"]["sent"] < 30, before   # mid-stream

        old = read_state(root)["processes"]["router"]
        os.killpg(old["pid"], signal.SIGKILL)
        killed = time.monotonic()
        print(f"router killed at frames sent {before['frames']['sent']}, fused {before['frames']['fused']}")

        def restarted() -> bool:
            p = read_state(root)["processes"]["router"]
            return p["alive"] and p["pid"] != old["pid"] and p["restarts"] == old["restarts"] + 1

        assert wait_for(restarted, 15, 0.1), read_state(root)["processes"]["router"]
        router_back = time.monotonic() - killed
        assert not pid_alive(old["pid"]) and read_state(root)["processes"]["router"]["last_exit"] == -signal.SIGKILL
        assert wait_for(lambda: healthy(api), 90, 0.2), api.get("/health").text
        health_back = time.monotonic() - killed
        print(f"router restarted by the supervisor {router_back:.1f} s after the kill; /health ok again after "
              f"{health_back:.1f} s")

        assert wait_for(lambda: api.get(f"/jobs/{job}").json()["state"] in ENDED, 300, 0.5), \
            api.get(f"/jobs/{job}").json()
        state = api.get(f"/jobs/{job}").json()
        frames = state["frames"]
        print(f"job {state['state']} {time.monotonic() - killed:.1f} s after the kill: {frames}; error {state['error']}")
        m = api.get(f"/jobs/{job}/map")
        assert m.status_code == 200, m.text
        in_map = m.json()["frames"]
        assert state["state"] in ("completed", "degraded"), state
        assert frames["sent"] == frames["total"] == 30, frames
        if state["state"] == "completed":
            assert frames["integrated"] == in_map == frames["sent"] and frames["missing"] == frames["failed"] == 0, \
                (frames, in_map)
        else:                               # degraded: what the map lacks is named, nothing more is missing
            assert frames["missing"] + frames["failed"] == frames["sent"] - in_map > 0, (frames, in_map)
            named = frames["missing_seqs"] or frames["failed_seqs"]
            assert named and named.split(",")[0].split("-")[0] in state["error"], state
        assert healthy(api), api.get("/health").text
        restarts = api.get("/health").json()["restarts"]
        print("restarts on /health:", restarts)
        assert read_state(root)["processes"]["router"]["restarts"] == old["restarts"] + 1

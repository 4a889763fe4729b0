"""The real stack as ``fusemap up`` (the real command line, a subprocess) starts it: the
supervisor, and docker-compose.yml's own commands and environment as local processes (router,
two 2D workers, one 3D worker, fusion, mapper, source, uvicorn API), running jobs on a small
synthetic test-split scene: maps score well above zero, fused+propsel is not worse than 3d
alone, the REST endpoints answer as documented, and the faults the design promises to survive
are survived: a detector worker killed mid-job, a mapper killed with SIGKILL (the supervisor
starts both again; ``fusemap status`` and ``/health`` count the restarts), malformed messages;
``fusemap down`` stops it all and nothing is restarted."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fusemap.runtime.bridge import LiveBridge
from fusemap.runtime.bus import open_session, payload_bytes, wait_for
from fusemap.runtime.compose_plan import plan
from fusemap.runtime.process_table import pid_alive, read_state
from fusemap.runtime.stack import stack_bus
from fusemap.runtime.wire import frame_message
from proto import ErrorReply, FrameMessage, keys
from tests.conftest import JOB_ENDED, free_port
from tests.waiting import assert_stays, wait_until

pytestmark = pytest.mark.slow
SOURCE = {"source": "office:5", "options": {"frames": 16, "size": "320x240", "time": "day"}}
COMPOSE_FILE = Path(__file__).resolve().parents[2] / "docker-compose.yml"


def fusemap(*argv: str, timeout: float = 120, cwd: Path | None = None, **env: str) -> subprocess.CompletedProcess:
    """The real ``fusemap`` command line, as a subprocess (run in ``cwd``, default this one)."""
    return subprocess.run([sys.executable, "-m", "fusemap", *argv], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env={**os.environ, **env})


class UpStack:
    """The stack ``fusemap up`` started under ``root``: its URL, router and recorded processes."""

    def __init__(self, root: Path, router: str, api_port: int, here: Path):
        self.root, self.router, self.url = root, router, f"http://127.0.0.1:{api_port}"
        self.here = here                    # the folder `fusemap up` ran in (not the compose file's)

    def process(self, name: str) -> dict:
        """What the supervisor records of one process (pid, alive, restarts, last_exit, ...)."""
        return read_state(self.root)["processes"][name]

    def kill(self, name: str) -> int:
        """SIGKILL one process (and its group); its pid."""
        pid = self.process(name)["pid"]
        os.killpg(pid, signal.SIGKILL)
        return pid

    def session(self, role: str):
        """A zenoh session on the stack's router, logged in as ``role`` (the compose file's
        credentials: the development ones unless ZENOH_SECRETS_DIR names others)."""
        return open_session(stack_bus(self.router, role))

    def restarted(self, name: str, old_pid: int, restarts: int = 1) -> bool:
        p = self.process(name)
        return p["alive"] and p["restarts"] == restarts and p["pid"] != old_pid


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    root = tmp_path_factory.mktemp("stack")
    s = UpStack(root, f"tcp/127.0.0.1:{free_port()}", free_port(), tmp_path_factory.mktemp("here"))
    up = fusemap("up", "--file", str(COMPOSE_FILE), "--dir", str(root), "--router", s.router,
                 "--api-port", s.url.rsplit(":", 1)[1], "--timeout", "180", timeout=240, cwd=s.here,
                 FUSEMAP_MAPPER_GRACE="20", FUSEMAP_JOB_STALL_TIMEOUT="120")
    assert up.returncode == 0 and "FuseMap is up" in up.stdout, (up.stdout, up.stderr)
    try:
        yield s
    finally:
        fusemap("down", "--dir", str(root))



def frames_of(state: dict) -> dict:
    """A job's frame counts total, sent and fused (the job's JSON has more)."""
    return {k: state["frames"][k] for k in ("total", "sent", "fused")}


def run_job(api, body, timeout=600, on_progress=None):
    r = api.post("/jobs", json=body)
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    last = {}

    def ended():
        last["state"] = api.get(f"/jobs/{job}").json()
        if on_progress:
            on_progress(last["state"])
        return last["state"] if last["state"]["state"] in JOB_ENDED else None

    return job, wait_until(ended, timeout, interval=0.3, what=lambda: f"job {job} finished ({last['state']})")


def test_the_local_stack_runs_the_compose_files_commands():
    specs = plan("/tmp/x", "tcp/127.0.0.1:1", 8123)
    names = [s.name for s in specs]
    assert names == ["detector2d-1", "detector2d-2", "detector3d-1", "fusion-1", "mapper-1", "source-1",
                     "coordinator-1", "api-1"]
    api, coordinator, source = specs[-1], specs[-2], specs[-3]
    assert api.argv[1:] == ["-m", "services.api.main"] and api.env["FUSEMAP_API_PORT"] == "8123"
    assert coordinator.env["FUSEMAP_JOBS_STATE_DIR"] == "/tmp/x/volumes/coordinator-state/coordinator"
    assert source.argv[1:] == ["-m", "services.source.main"] and source.env["FUSEMAP_DATA_ROOT"] == "/tmp/x/volumes/data"
    assert specs[0].env["FUSEMAP_DETECTOR2D_MODEL"] == "instance2d"


@pytest.fixture(scope="module")
def fused_job(api):
    return run_job(api, {**SOURCE, "mode": "fused+propsel"})


def test_a_job_completes_and_its_map_scores_well_above_zero(api, fused_job):
    job, state = fused_job
    assert state["state"] == "completed", state
    assert frames_of(state) == {"total": 16, "sent": 16, "fused": 16}
    assert {"detector2d", "detector3d", "depthseg", "fuse"} <= set(state["stage_seconds_per_frame"])
    assert state["workers"] == {"detector2d": 2, "detector3d": 1}
    ev = api.get(f"/jobs/{job}/evaluation").json()
    print("fused+propsel evaluation", ev)
    assert ev["complete"] and ev["OMQ"] > 0.1 and ev["TP"] >= 15, ev


def test_rest_endpoints_answer_as_documented(api, fused_job):
    job, _ = fused_job
    m = api.get(f"/jobs/{job}/map").json()
    assert m["complete"] and len(m["class_list"]) == 31 and m["objects"]
    assert all(len(o["label_probs"]) == 31 and len(o["centroid"]) == 3 for o in m["objects"])
    objs = api.get(f"/jobs/{job}/map/objects").json()
    assert objs["count"] == len(m["objects"])
    top = objs["objects"][0]["class"]
    some = api.get(f"/jobs/{job}/map/objects", params={"class": top}).json()
    assert 1 <= some["count"] <= objs["count"] and all(o["class"] == top for o in some["objects"])
    c = objs["objects"][0]["centroid"]
    box = ",".join(str(v) for v in [c[0] - 0.01, c[1] - 0.01, c[2] - 0.01, c[0] + 0.01, c[1] + 0.01, c[2] + 0.01])
    assert api.get(f"/jobs/{job}/map/objects", params={"region": box}).json()["count"] >= 1
    assert any(j["id"] == job for j in api.get("/jobs").json()["jobs"])
    h = api.get("/health").json()
    assert h["status"] == "ok" and set(h["services"]) >= {"api", "fusion", "mapper", "detector2d", "detector3d"}
    metrics = api.get("/metrics").text
    fused = [line for line in metrics.splitlines() if line.startswith("fusemap_frames_fused_total{")]
    assert any('service="fusion"' in line for line in fused) and 'service="mapper"' in metrics


def test_fused_with_proposal_selection_is_not_worse_than_3d_alone(api, fused_job):
    job, _ = fused_job
    fused = api.get(f"/jobs/{job}/evaluation").json()["OMQ"]
    job3d, state = run_job(api, {**SOURCE, "mode": "3d"})
    assert state["state"] == "completed"
    only3d = api.get(f"/jobs/{job3d}/evaluation").json()["OMQ"]
    print("OMQ fused+propsel", fused, "3d", only3d)
    assert fused >= only3d, (fused, only3d)


def test_killing_a_detector_worker_mid_job_loses_no_frame_and_changes_nothing(stack, api, fused_job):
    job, _ = fused_job
    reference = api.get(f"/jobs/{job}/map").json()
    killed = {}

    def kill_once(state):
        if not killed and state["frames"]["fused"] >= 4:
            killed["pid"] = stack.kill("detector2d-1")
            killed["at"] = state["frames"]["fused"]

    job2, state = run_job(api, {**SOURCE, "mode": "fused+propsel"}, on_progress=kill_once)
    assert killed and state["state"] == "completed" and state["frames"]["fused"] == 16
    again = api.get(f"/jobs/{job2}/map").json()
    assert len(again["objects"]) == len(reference["objects"])
    for a, b in zip(again["objects"], reference["objects"]):
        assert np.allclose(a["centroid"], b["centroid"], atol=1e-6) and np.allclose(a["label_probs"], b["label_probs"], atol=1e-6)
    assert not pid_alive(killed["pid"])
    assert wait_for(lambda: stack.restarted("detector2d-1", killed["pid"]), 10), stack.process("detector2d-1")
    assert wait_for(lambda: api.get("/health").json()["workers"]["detector2d"] == 2, 60)


def test_a_mapper_killed_is_restarted_by_the_supervisor_with_every_map(stack, api, fused_job):
    job, _ = fused_job
    before = api.get(f"/jobs/{job}/map").json()
    old = stack.kill("mapper-1")
    assert wait_for(lambda: stack.restarted("mapper-1", old), 8), stack.process("mapper-1")
    assert stack.process("mapper-1")["last_exit"] == -signal.SIGKILL and not pid_alive(old)
    out = fusemap("status", cwd=stack.here)              # no --dir: the stack `fusemap up` started from here
    assert out.stdout.startswith(f"stack {stack.root}: {stack.url}, router {stack.router}\n"), out.stdout
    assert out.stdout == fusemap("status", "--dir", str(stack.root)).stdout
    processes = out.stdout.split("running jobs by owner")[0]    # the process table, not the owners' after it
    rows = {line.split()[1]: line.split() for line in processes.splitlines()[3:]}
    assert rows["mapper-1"][2:6] == [str(stack.process("mapper-1")["pid"]), "yes", "1", "SIGKILL"], out.stdout
    assert rows["fusion-1"][3:5] == ["yes", "0"] and rows["router"][3:5] == ["yes", "0"], out.stdout
    assert out.returncode == 0, out.stdout                 # the supervisor and every process are alive
    assert wait_for(lambda: api.get(f"/jobs/{job}/map").status_code == 200, 60)
    assert api.get(f"/jobs/{job}/map").json() == before
    restarts = api.get("/health").json()["restarts"]
    assert restarts["mapper"] == {"mapper-1": 1} and restarts["detector2d"] == {"detector2d-1": 1, "detector2d-2": 0}
    assert restarts["fusion"] == {"fusion-1": 0} and restarts["api"] == {"api-1": 0}, restarts


def _worker_reply(session, kind, payload):
    (reply,) = list(session.get(keys.worker_infer(kind, f"{kind}-1"), payload=payload, timeout=20))
    return ErrorReply.decode(payload_bytes(reply.err)) if reply.ok is None else payload_bytes(reply.ok)


def test_malformed_messages_are_counted_and_skipped(stack, api):
    """Garbage on a running job's keys is counted by its owners (fusion, the mapper) and skipped,
    and the job completes; garbage for a job nobody owns reaches no one; the workers answer
    garbage with an error naming it."""
    session = stack.session("admin")          # any key: it puts what no service would
    try:
        for key in (keys.frames("junk"), keys.fused("junk"), keys.control("junk")):
            session.put(key, b"\x00\x01 not msgpack")
        body = {**SOURCE, "options": {**SOURCE["options"], "frames": 12, "window": 1}, "mode": "fused+propsel"}
        r = api.post("/jobs", json=body)
        assert r.status_code == 202, r.text
        running = r.json()["id"]
        for key in (keys.frames(running), keys.fused(running)):              # its owners hear these
            session.put(key, b"\x00\x01 not msgpack")
        for kind in ("detector2d", "detector3d"):
            err = _worker_reply(session, kind, b"garbage")
            assert isinstance(err, ErrorReply) and "not a msgpack message" in err.message
            tiny = FrameMessage("junk", 0, 0.0, np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8), np.uint16),
                                np.array([[5.0, 0, 4], [0, 5.0, 4], [0, 0, 1]]), np.eye(4))
            answer = _worker_reply(session, kind, tiny.encode())      # a valid frame the model may refuse
            assert isinstance(answer, (bytes, ErrorReply))
            if isinstance(answer, ErrorReply):
                assert answer.field == "frame" and answer.message
        state = wait_until(lambda: (j := api.get(f"/jobs/{running}").json())["state"] in JOB_ENDED and j, 600,
                           interval=0.3, what=f"job {running} finished")
    finally:
        session.close()
    assert state["state"] == "completed" and state["frames"]["fused"] == 12, state
    metrics = api.get("/metrics").text
    bad = [line for line in metrics.splitlines() if line.startswith("fusemap_bad_messages_total")]
    assert any('service="fusion"' in line for line in bad) and any('service="mapper"' in line for line in bad)


def test_a_live_job_maps_the_frames_a_robot_bridge_publishes(stack, api):
    from fusemap.sim.world import World

    r = api.post("/jobs", json={"source": "live", "mode": "fused+propsel"})
    assert r.status_code == 202
    job, token = r.json()["id"], r.json()["bridge_token"]
    assert wait_for(lambda: api.get(f"/jobs/{job}").json()["state"] == "running", 10)
    world = World.build("apartment:5", 0, "day")
    bridge = stack.session("bridge")
    live = LiveBridge(bridge, job, token)
    try:
        n = 0
        for f in world.frames(10, 320, 240):
            live.send(frame_message(job, f))       # with the job's token; BLOCK, as a bridge must
            n += 1
            # the bridge's pace: the next frame once this one is fused (each frame mapped in turn)
            wait_until(lambda: api.get(f"/jobs/{job}").json()["frames"]["fused"] == n, 60, interval=0.1,
                       what=lambda: f"live frame {n - 1} fused: {api.get(f'/jobs/{job}').json()['frames']}")
        live.end(n)
        assert wait_for(lambda: api.get(f"/jobs/{job}").json()["state"] == "completed", 60)
    finally:
        bridge.close()
    m = api.get(f"/jobs/{job}/map").json()
    assert m["complete"] and m["frames"] == n and len(m["objects"]) >= 3
    assert api.get(f"/jobs/{job}/evaluation").status_code == 409        # a live source has no ground truth


def test_jobs_running_at_once_do_not_mix(api):
    a = api.post("/jobs", json={"source": "miniroom:5", "mode": "3d", "options": {"frames": 8, "time": "day"}}).json()["id"]
    b = api.post("/jobs", json={"source": "house:5", "mode": "2d", "options": {"frames": 6, "time": "day"}}).json()["id"]
    for job, frames in ((a, 8), (b, 6)):
        assert wait_for(lambda: api.get(f"/jobs/{job}").json()["state"] == "completed", 300)
        state = api.get(f"/jobs/{job}").json()
        assert frames_of(state) == {"total": frames, "sent": frames, "fused": frames}
        assert api.get(f"/jobs/{job}/map").json()["frames"] == frames
    assert "detector2d" not in api.get(f"/jobs/{a}").json()["stage_seconds_per_frame"]
    assert "detector3d" not in api.get(f"/jobs/{b}").json()["stage_seconds_per_frame"]


def test_fusemap_down_stops_everything_and_nothing_is_restarted(stack):
    state = read_state(stack.root)
    pids = [p["pid"] for p in state["processes"].values()] + [state["supervisor"]["pid"]]
    assert (stack.here / ".fusemap" / "last-stack").read_text() == f"{stack.root}\n"
    out = fusemap("down", cwd=stack.here)                # no --dir: the stack `fusemap up` started from here
    assert out.returncode == 0 and out.stdout.startswith("stopped 9 processes"), (out.stdout, out.stderr)
    assert not (stack.here / ".fusemap" / "last-stack").exists()
    assert read_state(stack.root) is None and not any(pid_alive(p) for p in pids)
    logs = {f.name: f.stat().st_size for f in (stack.root / "logs").iterdir()}
    # nothing started again: a restart would write to the logs, so they are watched for 3 s
    assert_stays(lambda: {f.name: f.stat().st_size for f in (stack.root / "logs").iterdir()} == logs, 3,
                 interval=0.2, what="the logs unchanged after fusemap down")
    assert fusemap("status", "--dir", str(stack.root)).returncode == 1

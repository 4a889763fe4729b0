"""The supervisor of ``fusemap up`` with real processes: a small compose file (a real zenoh
router and Python processes with every restart policy) run by the real supervisor process
(:func:`fusemap.runtime.supervisor.launch`). A process killed with SIGKILL is started again within a
few seconds and counted; ``on-failure:2`` gives up after two restarts, 1 s then 2 s apart;
``fusemap status`` (the real CLI) and the API's ``/health`` show the restarts; ``/health``
counts presence by liveliness token (a busy service is present, no query decides it) and stays
fast when a supervisor does not answer; ``fusemap status`` and ``fusemap down`` run without
``--dir`` from the folder ``fusemap up`` ran in find the stack it started; ``fusemap down`` stops
everything and restarts nothing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from fusemap.runtime.bus import BusConfig, open_session, wait_for
from fusemap.runtime.compose_plan import RestartPolicy, plan, router_spec
from fusemap.runtime.process_table import pid_alive, read_state, remember_stack, stop_recorded
from fusemap.runtime.supervisor import Backoff, launch
from proto import keys
from services.api.app import create_app
from tests.conftest import free_port, serving
from tests.waiting import assert_stays

REPO = Path(__file__).resolve().parents[2]

COMPOSE = """
services:
  router:
    image: "eclipse/zenoh:1.10.2"
    restart: unless-stopped
  sleeper:
    command: ["python", "-c", "import time; print('started', flush=True); time.sleep(600)"]
    deploy:
      replicas: 2
    restart: unless-stopped
  flaky:
    command: ["python", "-c", "import sys, time; print('started', time.time(), flush=True); sys.exit(3)"]
    restart: "on-failure:2"
  oneshot:
    command: ["python", "-c", "print('started', flush=True)"]
    restart: on-failure
  never:
    command: ["python", "-c", "import sys; sys.exit(1)"]
    restart: "no"
"""


def fusemap(*argv: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """The real ``fusemap`` command line, as a subprocess (run in ``cwd``, default this one)."""
    return subprocess.run([sys.executable, "-m", "fusemap", *argv], capture_output=True, text=True, timeout=120,
                          cwd=cwd)


def processes(root) -> dict:
    return (read_state(root) or {}).get("processes") or {}


@pytest.fixture(scope="module")
def supervised(tmp_path_factory):
    root = tmp_path_factory.mktemp("supervised")
    compose = root / "compose.yml"
    compose.write_text(COMPOSE)
    router = f"tcp/127.0.0.1:{free_port()}"
    sup = launch(root, router, free_port(), compose_file=compose)
    try:
        assert wait_for(lambda: processes(root).get("sleeper-2", {}).get("alive"), 60), \
            (root / "logs" / "supervisor.log").read_text()
        yield root, router, sup
    finally:
        stop_recorded(root)
        if sup.poll() is None:
            sup.kill()
        sup.wait(timeout=10)


@pytest.fixture(scope="module")
def here(supervised, tmp_path_factory):
    """A folder the stack was started from, as ``fusemap up --dir ROOT`` leaves it: a pointer to
    ``ROOT`` in its ``.fusemap/last-stack``."""
    folder = tmp_path_factory.mktemp("here")
    remember_stack(supervised[0], folder)
    return folder


# The policy objects

def test_restart_policies_are_compose_restart_values():
    assert str(RestartPolicy.parse(None)) == "no" and str(RestartPolicy.parse(False)) == "no"
    assert RestartPolicy.parse("on-failure:3") == RestartPolicy("on-failure", 3)
    always, unless, on_failure, no = (RestartPolicy.parse(v) for v in ("always", "unless-stopped", "on-failure", "no"))
    assert always.restarts(0, 99) and unless.restarts(-9, 5) and not no.restarts(1, 0)
    assert on_failure.restarts(1, 50) and on_failure.restarts(-9, 0) and not on_failure.restarts(0, 0)
    assert RestartPolicy("on-failure", 2).restarts(3, 1) and not RestartPolicy("on-failure", 2).restarts(3, 2)
    for bad in ("sometimes", "always:3", "on-failure:x", 5):
        with pytest.raises(ValueError, match="service 'x': restart must be one of"):
            RestartPolicy.parse(bad, "x")


def test_the_backoff_doubles_from_one_second_up_to_thirty():
    b = Backoff()
    assert [b.delay(n) for n in range(7)] == [1.0, 2.0, 4.0, 8.0, 16.0, 30.0, 30.0]
    assert b.delay(10_000) == 30.0 and b.reset_after == 10.0
    assert Backoff(first=0.1, cap=0.5).delay(3) == 0.5


def test_the_compose_files_restart_policy_reaches_every_process():
    specs = plan("/tmp/x", "tcp/127.0.0.1:1", 8123)
    assert {str(s.restart) for s in specs} == {"unless-stopped"}
    assert [s.service for s in specs][:2] == ["detector2d", "detector2d"]


def test_secrets_and_the_routers_config_are_files_of_this_host(tmp_path, monkeypatch):
    dev = REPO / "deploy" / "zenoh" / "dev"
    monkeypatch.delenv("ZENOH_SECRETS_DIR", raising=False)
    specs = {s.name: s for s in plan(tmp_path, "tcp/127.0.0.1:1", 8123)}
    assert specs["mapper-1"].env["FUSEMAP_ZENOH_PASSWORD_FILE"] == str(dev / "mapper.password")
    assert specs["api-1"].env["FUSEMAP_ZENOH_USER"] == "api"
    argv = router_spec("tcp/127.0.0.1:1").argv
    assert argv[-4:] == ["--config", str(REPO / "deploy" / "zenoh" / "router.json5"), "--users", str(dev / "users.txt")]
    assert argv[1:4] == ["-m", "fusemap.runtime.router", "tcp/127.0.0.1:1"]
    monkeypatch.setenv("ZENOH_SECRETS_DIR", str(tmp_path))          # compose's ${ZENOH_SECRETS_DIR:-...}
    specs = {s.name: s for s in plan(tmp_path, "tcp/127.0.0.1:1", 8123)}
    assert specs["fusion-1"].env["FUSEMAP_ZENOH_PASSWORD_FILE"] == str(tmp_path / "fusion.password")


# The supervisor, as fusemap up runs it

def test_policies_and_backoff_with_real_processes(supervised):
    root, _, _ = supervised
    assert wait_for(lambda: processes(root).get("flaky-1", {}).get("state") == "exited", 30), processes(root)
    p = processes(root)
    assert p["flaky-1"]["restarts"] == 2 and p["flaky-1"]["last_exit"] == 3 and not p["flaky-1"]["alive"]
    starts = [float(line.split()[1]) for line in (root / "logs" / "flaky-1.log").read_text().splitlines()
              if line.startswith("started")]
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    assert len(starts) == 3 and 0.9 < gaps[0] < 1.9 and 1.9 < gaps[1] < 3.5, gaps      # 1 s, then 2 s
    assert p["oneshot-1"]["state"] == "exited" and p["oneshot-1"]["restarts"] == 0 and p["oneshot-1"]["last_exit"] == 0
    assert p["never-1"]["state"] == "exited" and p["never-1"]["restarts"] == 0 and p["never-1"]["last_exit"] == 1
    assert p["router"]["alive"] and p["router"]["policy"] == "unless-stopped" and p["router"]["service"] == "router"


def test_a_killed_process_is_restarted_and_status_shows_it(supervised):
    root, _, _ = supervised
    before = processes(root)
    old = before["sleeper-1"]["pid"]
    os.killpg(old, signal.SIGKILL)
    assert wait_for(lambda: processes(root)["sleeper-1"]["restarts"] == 1 and processes(root)["sleeper-1"]["alive"], 5), \
        processes(root)
    after = processes(root)
    assert after["sleeper-1"]["pid"] != old and pid_alive(after["sleeper-1"]["pid"]) and not pid_alive(old)
    assert after["sleeper-1"]["last_exit"] == -signal.SIGKILL and after["sleeper-2"]["restarts"] == 0
    assert after["sleeper-2"]["pid"] == before["sleeper-2"]["pid"]
    events = [json.loads(line) for line in (root / "logs" / "supervisor.log").read_text().splitlines() if line.startswith("{")]
    assert any(e["msg"] == "process restarted" and e["process"] == "sleeper-1" and e["restarts"] == 1 for e in events)

    out = fusemap("status", "--dir", str(root))
    rows = {line.split()[1]: line.split() for line in out.stdout.splitlines()[3:]}
    assert rows["sleeper-1"][2:6] == [str(after["sleeper-1"]["pid"]), "yes", "1", "SIGKILL"], out.stdout
    assert rows["sleeper-2"][3:5] == ["yes", "0"] and rows["flaky-1"][3:6] == ["no", "2", "3"]
    assert "supervisor: pid" in out.stdout and "running" in out.stdout
    assert out.returncode == 1                     # never-1 and flaky-1 ended with an error, for good
    doc = json.loads(fusemap("status", "--dir", str(root), "--json").stdout)
    assert doc["supervisor"]["alive"] and doc["processes"]["sleeper-1"]["restarts"] == 1


def test_status_without_dir_shows_the_stack_started_from_this_folder(supervised, here, tmp_path):
    root, router, _ = supervised
    elsewhere = fusemap("status", cwd=tmp_path)
    assert (elsewhere.returncode, elsewhere.stdout) == \
        (1, "no stack recorded in .fusemap ('fusemap up' starts one; --dir names another folder)\n")
    out = fusemap("status", cwd=here)
    assert out.stdout.splitlines()[0] == f"stack {root}: {read_state(root)['url']}, router {router}"
    assert out.stdout == fusemap("status", "--dir", str(root)).stdout and out.returncode == 1


def test_health_shows_the_supervisors_restarts(supervised):
    root, router, _ = supervised
    app = create_app(bus=BusConfig(mode="client", connect=[router]), data_root=root / "data")
    with serving(app) as url, httpx.Client(base_url=url, timeout=10) as api:
        assert wait_for(lambda: api.get("/health").json()["restarts"] is not None, 10)
        t0 = time.monotonic()
        h = api.get("/health").json()
        assert time.monotonic() - t0 < 1.0
    assert h["restarts"]["sleeper"] == {"sleeper-1": 1, "sleeper-2": 0}
    assert h["restarts"]["flaky"] == {"flaky-1": 2} and h["restarts"]["router"] == {"router": 0}


def test_health_presence_is_by_liveliness_token_and_a_silent_supervisor_does_not_stall_it(router, tmp_path):
    """A 'busy mapper' holds its token and never answers; a 'supervisor' holds its token and
    never answers: /health lists the mapper as present, has no restarts, and answers in time."""
    held = []
    other = open_session(BusConfig(mode="client", connect=[router]))
    app = create_app(bus=BusConfig(mode="client", connect=[router]), data_root=tmp_path)
    try:
        with serving(app) as url, httpx.Client(base_url=url, timeout=10) as api:
            assert api.get("/health").json()["restarts"] is None                # no supervisor at all
            busy = other.liveliness().declare_token(keys.alive("mapper", "busy-1"))
            q1 = other.declare_queryable(keys.ALL_JOB_MAPS, held.append)         # a map query waits forever
            sup = other.liveliness().declare_token(keys.supervisor("silent-1"))
            q2 = other.declare_queryable(keys.supervisor("silent-1"), held.append)
            assert wait_for(lambda: "mapper" in api.get("/health").json()["services"], 10)
            t0 = time.monotonic()
            h = api.get("/health").json()
            took = time.monotonic() - t0
            assert h["services"]["mapper"] == ["busy-1"] and "mapper" not in h["missing"]
            assert h["restarts"] is None and held and took < 1.5, (h, took)
            busy.undeclare()
            assert wait_for(lambda: "mapper" in api.get("/health").json()["missing"], 10)
            for d in (sup, q1, q2):
                d.undeclare()
    finally:
        held.clear()
        other.close()


def test_fusemap_down_stops_everything_and_nothing_restarts(supervised, here):
    root, _, sup = supervised
    pids = [p["pid"] for p in processes(root).values() if p["alive"]]
    starts = (root / "logs" / "sleeper-2.log").read_text().count("started")
    out = fusemap("down", cwd=here)                # no --dir: the stack started from `here`
    assert out.returncode == 0 and out.stdout == "stopped 6 processes\n", out     # router, 2 sleepers, flaky, oneshot, never
    assert sup.wait(timeout=5) == 0
    assert read_state(root) is None and not any(pid_alive(p) for p in pids)
    assert not (here / ".fusemap" / "last-stack").exists()        # the stack is down: the pointer goes
    # the sleepers' policy restarts them: a supervisor still at work would start one again within 1 s
    assert_stays(lambda: (root / "logs" / "sleeper-2.log").read_text().count("started") == starts
                 and not any(pid_alive(p) for p in pids), 3.0, interval=0.1, what="nothing started again")
    assert fusemap("status", "--dir", str(root)).returncode == 1

"""/health says which fusion and mapper instance owns which running job, for real on one router:
two instances of each (the real services), the real 3D worker, source, coordinator and API.
Every live instance is listed (with [] when it owns nothing); a running job is listed under the
owners the coordinator recorded with it, and gone from them once it ends; a coordinator that
does not answer in time (its lock held) or is gone leaves ``owners`` null, and /health answers
within its bound all the same."""

from __future__ import annotations

import json
import time
from contextlib import ExitStack

import pytest
from fastapi.testclient import TestClient

from services.api.app import create_app
from services.api.routes.system import OWNERS_TIMEOUT
from fusemap.cli import main as fusemap
from fusemap.runtime.process_table import STATE_FILE, write_json
from tests.conftest import serving, wait_state
from tests.services import start_services
from tests.waiting import wait_until

FUSIONS, MAPPERS = ("fusion-a", "fusion-b"), ("mapper-a", "mapper-b")


@pytest.fixture
def stack(bus_config, tmp_path):
    """The services and the API (a TestClient); everything closed at the end, the API first (the
    test may close the coordinator before: closing it again does nothing)."""
    with ExitStack() as s:
        services = start_services(s, bus_config, tmp_path, fusions=FUSIONS, mappers=MAPPERS)
        client = s.enter_context(TestClient(create_app(bus=bus_config, data_root=services.data)))
        yield client, services.coordinator, services.coordinator.close


def health(client) -> tuple[dict, float]:
    """/health's body and how long it took, in seconds."""
    t0 = time.monotonic()
    r = client.get("/health")
    took = time.monotonic() - t0
    assert r.status_code in (200, 503), r.text
    return r.json(), took


def long_job(client) -> str:
    """A job of many frames, one in flight at a time: still running while the test looks."""
    r = client.post("/jobs", json={"source": "miniroom:1", "mode": "3d",
                                   "options": {"size": "64x48", "time": "day", "frames": 2000, "window": 1}})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def test_health_lists_every_live_instance_and_the_running_jobs_each_owns(stack, bus_config, tmp_path, capsys):
    client, coordinator, close_coordinator = stack
    idle = {"fusion": {i: [] for i in FUSIONS}, "mapper": {i: [] for i in MAPPERS}}
    assert wait_until(lambda: health(client)[0]["owners"] == idle, 30, interval=0.1,
                      what=lambda: f"/health listing every instance, owning nothing: {health(client)[0]}")

    jobs = [long_job(client) for _ in range(2)]
    for job in jobs:
        wait_state(client, job, states=("running",), timeout=60)
    owners = {job: client.get(f"/jobs/{job}").json()["owners"] for job in jobs}
    # the least loaded instance takes each new job: one each
    assert sorted(o["fusion"] for o in owners.values()) == list(FUSIONS), owners
    assert sorted(o["mapper"] for o in owners.values()) == list(MAPPERS), owners
    body, took = health(client)
    assert body["missing"] == ["detector2d workers"], body          # a 3D-only stack: nothing else missing
    assert took < 2.0
    expected = {role: {i: sorted(j for j, o in owners.items() if o[role] == i) for i in instances}
                for role, instances in (("fusion", FUSIONS), ("mapper", MAPPERS))}
    assert body["owners"] == expected
    assert all(len(held) == 1 for role in expected.values() for held in role.values())
    assert {i for i in body["services"]["fusion"]} == set(FUSIONS)
    assert {i for i in body["services"]["mapper"]} == set(MAPPERS)

    # `fusemap status` of a stack whose API (here a second app on a real port) says the same
    root = tmp_path / "stack"
    root.mkdir()
    with serving(create_app(bus=bus_config, data_root=tmp_path / "data")) as url:
        write_json(root / STATE_FILE, {"url": url, "router": "tcp/127.0.0.1:1", "pids": {}})
        capsys.readouterr()
        fusemap(["status", "--dir", str(root)])
        out = capsys.readouterr().out.splitlines()
        first = out.index("running jobs by owner (the API's /health):")
        rows = {tuple(line.split()[:2]): line.split()[2:] for line in out[first + 2:]}
        assert rows == {(role, i): ["1", *jobs] for role, held in expected.items() for i, jobs in held.items()}, out
        fusemap(["status", "--dir", str(root), "--json"])
        assert json.loads(capsys.readouterr().out)["owners"] == expected

    # a coordinator that does not answer in time (its lock held: its list waits) leaves owners
    # null, and /health does not wait for it longer than its bound
    with coordinator.coordinator.lock:
        body, took = health(client)
    assert body["owners"] is None and body["missing"] == ["detector2d workers"], body
    assert OWNERS_TIMEOUT <= took < OWNERS_TIMEOUT + 1.5, took
    assert health(client)[0]["owners"] == expected                   # it answers again

    for job in jobs:
        assert client.post(f"/jobs/{job}/cancel").status_code in (200, 202)
    for job in jobs:
        assert wait_state(client, job, timeout=60)["state"] == "cancelled"
    assert wait_until(lambda: health(client)[0]["owners"] == idle, 30, interval=0.1,
                      what=lambda: f"/health with the cancelled jobs gone from their owners: {health(client)[0]}")

    # no coordinator at all: nobody to ask, so owners is null at once
    close_coordinator()
    assert wait_until(lambda: "coordinator" in health(client)[0]["missing"], 30, interval=0.1,
                      what=lambda: f"/health missing the coordinator: {health(client)[0]}")
    body, took = health(client)
    assert body["owners"] is None and "coordinator" in body["missing"] and took < OWNERS_TIMEOUT, (body, took)

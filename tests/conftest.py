"""Shared fixtures: a real zenoh router on a free loopback port, the bus configuration of a
client of it (for services under test), and sessions connected to it.

Live jobs map every frame here unless a test asks for the live policy (a lag bound, keyframes:
``FUSEMAP_LIVE_*``, on by default for users): the suite's tests of live jobs count every frame in
the map, and a loaded CI machine must not make a frame wait past a lag bound. The tests of the
policy set it in the job's options or the coordinator's settings."""

from __future__ import annotations

import os
import socket
from contextlib import contextmanager

import pytest

from tests.waiting import wait_until

LIVE_POLICY_OFF = ("FUSEMAP_LIVE_MAX_LAG", "FUSEMAP_LIVE_KEYFRAME_TRANSLATION", "FUSEMAP_LIVE_KEYFRAME_ROTATION",
                   "FUSEMAP_LIVE_KEYFRAME_INTERVAL")


def pytest_configure(config):
    """The suite's live jobs map every frame (the module docstring); set when pytest starts, so a
    benchmark that imports :func:`free_port` from here keeps its own environment."""
    for name in LIVE_POLICY_OFF:
        os.environ.setdefault(name, "0")


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture
def router():
    from fusemap.runtime.bus import open_router

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_router([endpoint])
    yield endpoint
    session.close()


@pytest.fixture
def bus_config(router):
    """The configuration of a client session of the test router: pass it as a service's ``bus``."""
    from fusemap.runtime.bus import BusConfig

    return BusConfig(mode="client", connect=[router])


@contextmanager
def session_factory(default=None):
    """``make(config=None)``: a zenoh session per ``config`` (else ``default``, a BusConfig);
    every session it opened is closed when the block ends."""
    from fusemap.runtime.bus import open_session

    sessions = []

    def make(config=None):
        s = open_session(config or default)
        sessions.append(s)
        return s

    try:
        yield make
    finally:
        for s in sessions:
            if not s.is_closed():
                s.close()


@pytest.fixture
def bus(router):
    """A factory of client sessions on the test router; every session is closed at the end."""
    from fusemap.runtime.bus import BusConfig

    with session_factory(BusConfig(mode="client", connect=[router])) as make:
        yield lambda: make()


@pytest.fixture(autouse=True)
def jobs_state_dir(tmp_path_factory, monkeypatch):
    """Where a coordinator a test starts keeps its jobs (``FUSEMAP_JOBS_STATE_DIR``): a folder of
    the test's own, never ./state/coordinator; a test may set another."""
    folder = tmp_path_factory.mktemp("jobs-state")
    monkeypatch.setenv("FUSEMAP_JOBS_STATE_DIR", str(folder))
    return folder


@contextmanager
def coordinating(bus_config, **options):
    """A real job coordinator service on the test router for the block (``options``: its
    settings, ``delivery`` waits and timeouts, :class:`services.coordinator.main.CoordinatorService`);
    the API's job routes ask it."""
    from services.coordinator.main import CoordinatorService

    service = CoordinatorService(bus=bus_config, **options)
    try:
        yield service
    finally:
        service.close()


def real_tum_samples() -> list:
    """Folders of real TUM RGB-D frames under ``tests/data/tum_*`` (``rgb.txt`` beside ``rgb/``,
    ``depth/``, ``groundtruth.txt``), each with its source and licence in a README."""
    from pathlib import Path

    root = Path(__file__).resolve().parent / "data"
    return sorted(p for p in root.glob("tum_*") if (p / "rgb.txt").is_file())


@contextmanager
def serving(app, join_timeout: float = 10.0):
    """The app served by a real uvicorn on a free loopback port (lifespan on), in a thread;
    yields its base URL and stops the server on exit."""
    import threading

    import uvicorn

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error", lifespan="on"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_until(lambda: server.started, 20, what=f"uvicorn serving on port {port}")
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=join_timeout)


def view_of(target, distance: float = 2.0, wall: float = 3.0) -> dict:
    """The FusedDetections fields of a frame that saw ``target`` (map frame, metres): a camera
    ``distance`` in front of it along -x looking along +x, an 80x60 depth image of a wall
    ``wall`` metres behind it. Detections sent with these count misses for what they leave out."""
    import numpy as np

    x, y, z = (float(v) for v in target)
    T = np.array([[0, 0, 1, x - distance], [-1, 0, 0, y], [0, -1, 0, z], [0, 0, 0, 1.0]])
    K = np.array([[80.0, 0, 40.0], [0, 80.0, 30.0], [0, 0, 1]])
    depth = np.full((60, 80), int(1000 * (distance + wall)), np.uint16)
    return {"T_map_cam": T, "view_depth": depth, "view_K": K}


JOB_ENDED = ("completed", "degraded", "failed", "cancelled")


def wait_state(client, job: str, states=JOB_ENDED, timeout: float = 60) -> dict:
    """The API's ``GET /jobs/{job}`` once the job is in one of ``states`` (by default: ended);
    AssertionError after ``timeout`` seconds, with the job as it was."""
    last = {}

    def in_states():
        last.update(body=client.get(f"/jobs/{job}").json())
        return last["body"] if last["body"]["state"] in states else None

    return wait_until(in_states, timeout, interval=0.05,
                      what=lambda: f"job {job} in one of {states} (it is {last['body']['state']}: {last['body']})")

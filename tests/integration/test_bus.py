"""The bus over a real zenoh router: liveness tracking of services and workers, and load-balanced
dispatch (balancing, back-pressure, re-dispatch when a worker dies or stalls, error replies)."""

from __future__ import annotations

import threading
import time

import pytest

from fusemap.runtime.bus import wait_for
from fusemap.runtime.dispatch import DispatchError, Dispatcher
from fusemap.runtime.liveness import track_services, track_workers
from fusemap.runtime.settings import ServiceSettings, SettingsError, load
from proto import keys
from tests.waiting import assert_stays


class Worker:
    """A real zenoh worker: liveliness token plus an infer queryable that tags its answers."""

    def __init__(self, session, name: str, delay: float = 0.0, stall: bool = False, fail_on: bytes | None = None):
        self.name, self.delay, self.stall, self.fail_on = name, delay, stall, fail_on
        self.seen: list[bytes] = []
        self.active = 0
        self.peak = 0
        self._lock = threading.Lock()
        self.queryable = session.declare_queryable(keys.worker_infer("detector2d", name), self._on_query)
        self.token = session.liveliness().declare_token(keys.worker("detector2d", name))

    def _on_query(self, query) -> None:
        payload = query.payload.to_bytes()
        self.seen.append(payload)
        if self.stall:
            self.held = getattr(self, "held", []) + [query]   # holds the query, never answers
            return
        def answer():
            with self._lock:
                self.active += 1
                self.peak = max(self.peak, self.active)
            time.sleep(self.delay)       # the inference time of this fake worker: the load under test, not a wait
            with self._lock:
                self.active -= 1
            if self.fail_on is not None and payload == self.fail_on:
                query.reply_err(b"bad frame: rgb has shape (1, 1)")
            else:
                query.reply(query.key_expr, self.name.encode() + b":" + payload)
            query.drop()
        threading.Thread(target=answer, daemon=True).start()


def test_bus_config_from_the_settings(monkeypatch):
    monkeypatch.setenv("FUSEMAP_ZENOH_CONNECT", "tcp/10.0.0.5:7447, tcp/10.0.0.6:7447")
    c = load(ServiceSettings).bus()
    assert c.mode == "client" and c.connect == ["tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447"]
    monkeypatch.delenv("FUSEMAP_ZENOH_CONNECT")
    assert load(ServiceSettings).bus().connect == ["tcp/127.0.0.1:7447"]
    assert load(ServiceSettings, zenoh_mode="router").bus().connect == []
    monkeypatch.setenv("FUSEMAP_ZENOH_MODE", "server")
    with pytest.raises(SettingsError, match="FUSEMAP_ZENOH_MODE"):
        load(ServiceSettings)
    monkeypatch.delenv("FUSEMAP_ZENOH_MODE")
    with pytest.raises(SettingsError, match="FUSEMAP_ZENOH_CONFIG.*not a file"):
        load(ServiceSettings, zenoh_config="/nonexistent.json5").bus()


def test_one_tracker_follows_services_and_workers_as_they_come_and_go(bus):
    early, w1 = bus(), bus()
    tokens = [early.liveliness().declare_token(keys.alive("fusion", "f1")),  # declared before the trackers
              w1.liveliness().declare_token(keys.worker("detector2d", "w1"))]
    watcher = bus()
    changes = []
    services = track_services(watcher)
    workers = track_workers(watcher)
    only2d = track_workers(watcher, "detector2d", on_change=lambda *c: changes.append(c))
    try:
        late = bus()
        tokens += [late.liveliness().declare_token(keys.alive("mapper", "m1")),
                   late.liveliness().declare_token(keys.worker("detector3d", "v1"))]
        assert wait_for(lambda: services.groups() == {"fusion": ["f1"], "mapper": ["m1"]}, 5), services.groups()
        assert wait_for(lambda: workers.counts(keys.WORKER_KINDS) == {"detector2d": 1, "detector3d": 1}, 5)
        assert only2d.ids("detector2d") == ["w1"] and only2d.ids("detector3d") == []
        w1.close()                                                          # a worker dies
        assert wait_for(lambda: workers.counts(keys.WORKER_KINDS) == {"detector2d": 0, "detector3d": 1}, 5)
        assert wait_for(lambda: only2d.ids() == [], 5)
        assert changes == [("detector2d", "w1", True), ("detector2d", "w1", False)]
        early.close()
        assert wait_for(lambda: services.ids("fusion") == [] and services.ids() == ["m1"], 5)
    finally:
        for t in (services, workers, only2d):
            t.close()


def test_requests_spread_over_workers_with_bounded_in_flight(bus):
    w1, w2 = Worker(bus(), "w1", delay=0.05), Worker(bus(), "w2", delay=0.05)
    d = Dispatcher(bus(), "detector2d", timeout=5, max_in_flight=2)
    try:
        assert wait_for(lambda: d.workers == ["w1", "w2"], 5)
        futs = [d.submit(f"f{i}".encode()) for i in range(30)]
        results = [f.result(timeout=20) for f in futs]
        assert sorted(r.split(b":")[1] for r in results) == sorted(f"f{i}".encode() for i in range(30))
        assert len(w1.seen) >= 8 and len(w2.seen) >= 8
        assert w1.peak <= 2 and w2.peak <= 2
    finally:
        d.close()


def test_a_killed_worker_loses_no_request(bus):
    doomed = bus()
    w1 = Worker(doomed, "w1", delay=0.1)
    w2 = Worker(bus(), "w2", delay=0.1)
    d = Dispatcher(bus(), "detector2d", timeout=3, max_in_flight=2)
    try:
        assert wait_for(lambda: len(d.workers) == 2, 5)
        futs = [d.submit(f"f{i}".encode()) for i in range(20)]
        assert wait_for(lambda: len(w1.seen) >= 3, 5)
        doomed.close()                                   # the worker dies mid-job
        results = [f.result(timeout=30) for f in futs]
        assert len(results) == 20 and len({r.split(b":")[1] for r in results}) == 20
        assert wait_for(lambda: d.workers == ["w2"], 5)
    finally:
        d.close()


def test_a_stalled_worker_times_out_and_the_request_goes_elsewhere(bus):
    Worker(bus(), "stuck", stall=True)
    good = Worker(bus(), "good")
    d = Dispatcher(bus(), "detector2d", timeout=0.5, max_in_flight=1)
    try:
        assert wait_for(lambda: len(d.workers) == 2, 5)
        results = [f.result(timeout=20) for f in [d.submit(f"f{i}".encode()) for i in range(6)]]
        assert all(r.startswith(b"good:") for r in results)
        assert d.stats["timeouts"] >= 1 and d.stats["retried"] >= 1
    finally:
        d.close()


def test_an_error_reply_fails_the_request_without_retrying(bus):
    w = Worker(bus(), "w1", fail_on=b"bad")
    d = Dispatcher(bus(), "detector2d", timeout=2)
    try:
        assert wait_for(lambda: d.workers == ["w1"], 5)
        bad, good = d.submit(b"bad"), d.submit(b"ok")
        with pytest.raises(DispatchError, match="rgb has shape") as e:
            bad.result(timeout=10)
        assert e.value.remote and good.result(timeout=10) == b"w1:ok"
        assert w.seen.count(b"bad") == 1
    finally:
        d.close()


def test_requests_wait_for_a_worker_to_appear(bus):
    d = Dispatcher(bus(), "detector2d", timeout=2)
    try:
        fut = d.submit(b"early")
        # what is tested is that nothing happens: with no worker live the request waits (no error,
        # no reply) for as long as it takes one to appear
        assert_stays(lambda: not fut.done(), 0.3, what="the request waits while no worker is live")
        Worker(bus(), "late")
        assert fut.result(timeout=10) == b"late:early"
    finally:
        d.close()

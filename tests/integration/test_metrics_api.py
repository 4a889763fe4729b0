"""The API's /metrics with several services running on a real router (two detector2d workers, a
detector3d worker, fusion and mapper, all in this process): one family per metric name over
every instance, valid Prometheus text (and OpenMetrics when asked), escaped label values,
histograms of seconds per frame with buckets, sum and count, queue depths and worker counts."""

from __future__ import annotations

import threading

import httpx
import pytest
import uvicorn
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from prometheus_client.openmetrics.exposition import CONTENT_TYPE_LATEST as OPENMETRICS_CONTENT_TYPE
from prometheus_client.openmetrics.parser import text_string_to_metric_families as openmetrics_families
from prometheus_client.parser import text_string_to_metric_families

from fusemap.runtime.bus import publish, wait_for
from fusemap.runtime.wire import frame_from_message, frame_message
from fusemap.sim.world import World
from proto import FrameMessage, keys
from services.api.app import create_app
from services.coordinator.main import CoordinatorService
from services.detector2d.main import Detector2DService
from services.detector3d.main import Detector3DService
from services.fusion.main import FusionService
from services.mapper.main import MapperService
from services.source.main import SourceService
from tests.conftest import free_port
from tests.owners import give
from tests.waiting import wait_until

WEIRD = 'a "quoted" \\ back\\slash\nand a second line'


@pytest.fixture(scope="module")
def frames():
    return list(World.build("office:5", 0, "day").frames(2, 160, 120))


@pytest.fixture
def running(router, bus_config, tmp_path, monkeypatch):
    """Every service but the router in this process, and the API served by uvicorn."""
    monkeypatch.setenv("FUSEMAP_JOBS_STATE_DIR", str(tmp_path / "state" / "jobs"))
    services = {}
    server = thread = None
    try:
        services["d2-1"] = Detector2DService(bus=bus_config, instance="d2-1")
        services["d2-2"] = Detector2DService(bus=bus_config, instance="d2-2", model=services["d2-1"].model)
        services["d3-1"] = Detector3DService(bus=bus_config, instance="d3-1")
        services["fusion"] = FusionService(bus=bus_config, instance="fusion-1", branch_deadline=60.0)
        services["mapper"] = MapperService(bus=bus_config, instance="mapper-1", state_dir=tmp_path / "state")
        services["source"] = SourceService(bus=bus_config, instance="source-1", data_root=tmp_path / "data")
        services["coordinator"] = CoordinatorService(bus=bus_config, instance="coordinator-1")
        app = create_app(bus=bus_config, data_root=tmp_path / "data")
        port = free_port()
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error", lifespan="on"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        assert wait_for(lambda: server.started, 20)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=20) as client:
            assert wait_for(lambda: client.get("/health").status_code == 200, 20), client.get("/health").text
            yield client, services
    finally:
        if server is not None:
            server.should_exit = True
            thread.join(timeout=10)
        for s in reversed(list(services.values())):
            s.close()


def _run_frames(client_session, services, frames, job="m1") -> None:
    fusion, mapper = services["fusion"], services["mapper"]
    for owner in (fusion, mapper):                    # the job handed to each on its owner key, as the coordinator does
        give(client_session, owner, job, mode="fused")
    assert job in fusion.job_settings and job in mapper.maps
    publish(client_session, keys.frames(job), b"\x00 not msgpack")                    # counted, skipped
    for f in frames:
        publish(client_session, keys.frames(job), frame_message(job, f).encode())
    assert wait_for(lambda: mapper.metrics.get("frames_integrated_total") == len(frames), 120)
    assert wait_for(lambda: fusion.metrics.get("bad_messages_total", key="frames") == 1, 10)


def _samples(fams: dict, name: str, **labels) -> list:
    return [s for s in fams[name].samples if all(s.labels.get(k) == v for k, v in labels.items())]


def test_metrics_from_every_service_are_one_valid_family_each(running, bus, frames):
    client, services = running
    _run_frames(bus(), services, frames)
    services["fusion"].metrics.inc("odd_labels_total", help="a label value that needs escaping", why=WEIRD)

    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"] == CONTENT_TYPE_LATEST
    text = r.text
    types = [line.split()[2] for line in text.splitlines() if line.startswith("# TYPE ")]
    helps = [line.split()[2] for line in text.splitlines() if line.startswith("# HELP ")]
    assert len(types) == len(set(types)) and len(helps) == len(set(helps)), "a family is declared twice"
    fams = {f.name: f for f in text_string_to_metric_families(text)}

    instances = {(s.labels["service"], s.labels["instance"]) for s in fams["fusemap_uptime_seconds"].samples}
    assert instances == {("detector2d", "d2-1"), ("detector2d", "d2-2"), ("detector3d", "d3-1"),
                         ("fusion", "fusion-1"), ("mapper", "mapper-1"), ("source", "source-1"),
                         ("coordinator", "coordinator-1")}
    assert [s.value for s in _samples(fams, "fusemap_bad_messages", service="fusion", key="frames")] == [1]
    assert _samples(fams, "fusemap_frames_fused", service="fusion")[0].value == 2
    assert _samples(fams, "fusemap_frames_integrated", service="mapper")[0].value == 2
    assert _samples(fams, "fusemap_odd_labels")[0].labels["why"] == WEIRD
    # the bytes a worker was asked with and answered: each frame once per branch, the answer the
    # worker gives that frame (the two detector2d workers share one model; their names are as long)
    sent = sum(len(frame_message("m1", f).encode()) for f in frames)
    asked = [frame_from_message(FrameMessage.decode(frame_message("m1", f).encode())) for f in frames]
    for kind, worker in (("detector2d", services["d2-1"]), ("detector3d", services["d3-1"])):
        assert sum(s.value for s in _samples(fams, "fusemap_request_bytes", service=kind)) == sent
        answered = sum(len(worker.infer("m1", frame)[0]) for frame in asked)
        assert sum(s.value for s in _samples(fams, "fusemap_reply_bytes", service=kind)) == answered

    # seconds per frame: every stage a histogram with cumulative buckets up to +Inf = count, and a sum
    hist = fams["fusemap_frame_stage_seconds"]
    assert hist.type == "histogram"
    stages = {(s.labels["service"], s.labels["stage"]) for s in hist.samples}
    assert {("fusion", st) for st in ("detector2d", "detector3d", "wait", "depthseg", "rectify", "fuse", "total")} <= stages
    assert {("detector3d", "infer"), ("mapper", "integrate")} <= stages
    assert any(svc == "detector2d" and st == "infer" for svc, st in stages)
    series = {tuple(sorted((k, v) for k, v in s.labels.items() if k != "le")) for s in hist.samples}
    for labels in series:
        mine = [s for s in hist.samples if tuple(sorted((k, v) for k, v in s.labels.items() if k != "le")) == labels]
        buckets = [s for s in mine if s.name.endswith("_bucket")]
        count = [s.value for s in mine if s.name.endswith("_count")]
        total = [s.value for s in mine if s.name.endswith("_sum")]
        assert buckets and buckets[-1].labels["le"] == "+Inf" and len(count) == 1 and len(total) == 1, labels
        assert [b.value for b in buckets] == sorted(b.value for b in buckets) and buckets[-1].value == count[0]
        assert total[0] >= 0
    frames_fused = _samples(fams, "fusemap_frame_stage_seconds", service="fusion", stage="total")
    assert [s.value for s in frames_fused if s.name.endswith("_count")] == [2]

    # queue depths of fusion's dispatchers, worker counts from the API, jobs from the coordinator
    for kind in ("detector2d", "detector3d"):
        assert len(_samples(fams, "fusemap_dispatch_pending", service="fusion", kind=kind)) == 1
        assert len(_samples(fams, "fusemap_dispatch_in_flight", service="fusion", kind=kind)) == 1
    workers = {s.labels["kind"]: s.value for s in _samples(fams, "fusemap_workers", service="api")}
    assert workers == {"detector2d": 2, "detector3d": 1}
    jobs = {s.labels["state"]: s.value for s in _samples(fams, "fusemap_jobs", service="coordinator")}
    assert jobs == {"queued": 0, "running": 0, "completed": 0, "degraded": 0, "failed": 0, "cancelled": 0}
    assert _samples(fams, "fusemap_metrics_replies", service="api")[0].value == 7
    assert "fusemap_metrics_problems" not in fams
    assert _samples(fams, "fusemap_http_requests", service="api", path="/health")


def test_openmetrics_is_served_when_asked_and_parses_strictly(running, bus, frames):
    client, services = running
    _run_frames(bus(), services, frames[:1])
    services["mapper"].metrics.inc("odd_labels_total", why=WEIRD)
    r = client.get("/metrics", headers={"Accept": "application/openmetrics-text; version=1.0.0, text/plain;q=0.5"})
    assert r.status_code == 200 and r.headers["content-type"] == OPENMETRICS_CONTENT_TYPE
    assert r.text.endswith("# EOF\n")
    fams = {f.name: f for f in openmetrics_families(r.text)}
    assert fams["fusemap_frame_stage_seconds"].type == "histogram"
    assert fams["fusemap_uptime_seconds"].type == "gauge" and len(fams["fusemap_uptime_seconds"].samples) == 7
    assert _samples(fams, "fusemap_odd_labels", service="mapper")[0].labels["why"] == WEIRD
    plain = client.get("/metrics", headers={"Accept": "*/*"})
    assert plain.headers["content-type"] == CONTENT_TYPE_LATEST and "# EOF" not in plain.text


def test_a_reply_that_is_not_prometheus_text_is_left_out_and_counted(running, bus):
    client, _ = running
    session = bus()
    rogue = session.declare_queryable(keys.metrics("rogue", "r-1"),
                                      lambda q: q.reply(keys.metrics("rogue", "r-1"), b"# TYPE fusemap_maps counter\nnot { text"))
    try:
        gathered = []

        def rogue_answered() -> bool:                       # its queryable reached through the router
            gathered.append({f.name: f for f in text_string_to_metric_families(client.get("/metrics").text)})
            return _samples(gathered[-1], "fusemap_metrics_replies", service="api")[0].value == 8

        wait_until(rogue_answered, 10, interval=0.1, what="a metrics gather with the rogue's reply")
        first = gathered[-1]
        assert all(s.labels["service"] != "rogue" for f in first.values() for s in f.samples)
        assert first["fusemap_metrics_problems"].samples[0].value == 1      # counted in the gather it came in
        again = {f.name: f for f in text_string_to_metric_families(client.get("/metrics").text)}
        assert again["fusemap_metrics_problems"].samples[0].value == 2      # and in each gather after
        assert _samples(again, "fusemap_metrics_replies", service="api")[0].value == 8
    finally:
        rogue.undeclare()

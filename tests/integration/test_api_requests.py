"""The REST API served by uvicorn on a real router: bad requests get 4xx with a message (never a
500), paths outside the data root are refused, the token guards state changes."""

from __future__ import annotations

import re

import httpx
import pytest

from tests.conftest import coordinating, free_port, serving, wait_state
from tests.waiting import wait_until
from fusemap.runtime.bus import BusConfig
from services.api.app import create_app


@pytest.fixture(scope="module")
def router():
    """The module's own zenoh router (the API below serves every test of the module)."""
    from fusemap.runtime.bus import open_router

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_router([endpoint])
    yield endpoint
    session.close()


@pytest.fixture(scope="module")
def api(router, tmp_path_factory):
    """One API, source service and coordinator for the module: its tests only ask, refused, and
    the one job they start fails on its own (no test counts the jobs)."""
    from services.source.main import SourceService

    tmp_path = tmp_path_factory.mktemp("api")
    (tmp_path / "data" / "seqs").mkdir(parents=True)
    (tmp_path / "outside").mkdir()
    # the source service checks sequence paths and renders scenes (the API has no open3d)
    source = SourceService(bus=BusConfig(mode="client", connect=[router]), data_root=tmp_path / "data", instance="src1")
    app = create_app(bus=BusConfig(mode="client", connect=[router]), data_root=tmp_path / "data", token="s3cret")
    # no fusion or mapper instance to wait for: a job waits 0.5 s for them (source_wait), not 5;
    # the source service is seen before any job is asked for
    with coordinating(BusConfig(mode="client", connect=[router]), job_stall_timeout=2.0, source_wait=0.5,
                      jobs_state_dir=tmp_path / "jobs") as c, \
            serving(app) as url:
        wait_until(lambda: c.coordinator._sources.ids("source") == ["src1"], 10,
                   what="the coordinator sees the source service")
        with httpx.Client(base_url=url, timeout=20,
                          headers={"Authorization": "Bearer s3cret"}) as client:
            yield client, tmp_path
    source.close()


@pytest.mark.parametrize("body, status, field, words", [
    ({"source": "office:2", "mode": "magic"}, 400, "mode", "is not one of"),
    ({"source": "castle:1"}, 400, "source", "unknown environment"),
    ({"source": "office:9"}, 400, "source", "variation 1..5"),
    ({"source": "../outside"}, 403, "source", "outside the data root"),
    ({"source": "/etc"}, 403, "source", "outside the data root"),
    ({"source": "seqs/missing"}, 404, "source", "no sequence"),
    ({"source": "seqs"}, 422, "source", "not a recognised sequence"),
    ({"source": "office:2", "options": {"frames": 0}}, 400, "options.frames", "from 1 to 2000"),
    ({"source": "office:2", "options": {"size": "huge"}}, 400, "options.size", "WIDTHxHEIGHT"),
    ({"source": "office:2", "options": {"colour": 1}}, 400, "options", "unknown option"),
    ({"source": "office:2", "options": {"window": 0}}, 400, "options.window", "from 1 to 64"),
    ({"source": "office:2", "options": {"fusion": {"nms": 1}}}, 400, "options.fusion", "unknown fusion option 'nms'"),
    ({"source": "office:2", "options": {"fusion": {"unconfirmed": "keep"}}}, 400, "options.fusion", "'drop' or 'downweight'"),
    ({"mode": "3d"}, 422, "source", "Field required"),
    ({"source": 5}, 422, "source", "valid string"),
])
def test_bad_job_requests_get_4xx_naming_the_field(api, body, status, field, words):
    client, _ = api
    r = client.post("/jobs", json=body)
    assert r.status_code == status, r.text
    assert r.json()["field"] == field and words in r.json()["error"]


@pytest.mark.parametrize("options", [{"frames": 0}, {"window": 65}, {"size": "8x8"}, {"fusion": {"nms_iou": 2}},
                                     {"fusion": {"nms": 1}}, {"colour": 1}])
def test_the_bus_and_the_api_refuse_a_job_with_the_same_words(api, router, options):
    """One schema of a job's options: a JobCommand sent straight to the coordinator is refused
    with the field and the words POST /jobs answers the same request with."""
    from fusemap.runtime.bus import open_session, payload_bytes
    from proto import ErrorReply, JobCommand, keys

    client, _ = api
    r = client.post("/jobs", json={"source": "office:2", "mode": "3d", "options": options})
    assert r.status_code == 400, r.text
    session = open_session(BusConfig(mode="client", connect=[router]))
    try:
        (reply,) = list(session.get(keys.COORDINATOR_JOBS, timeout=10,
                                    payload=JobCommand("create", source="office:2", mode="3d", options=options).encode()))
    finally:
        session.close()
    err = ErrorReply.decode(payload_bytes(reply.err))
    assert (err.code, err.field, err.message) == ("bad_request", r.json()["field"], r.json()["error"])


def test_a_sequence_with_a_scenes_options_is_refused_naming_them(api):
    client, _ = api
    r = client.post("/jobs", json={"source": "seqs/any", "options": {"frames": 3, "window": 2}})
    assert r.status_code == 400 and r.json() == {
        "field": "options", "error": "unknown option(s) ['frames']; sequence sources take ['fusion', 'gravity', 'poses', 'reader', 'window']"}


def test_malformed_json_and_unknown_jobs(api):
    client, _ = api
    r = client.post("/jobs", content=b"{not json", headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["error"]
    for path in ("/jobs/nope", "/jobs/nope/map", "/jobs/nope/evaluation", "/jobs/nope/map/objects"):
        r = client.get(path)
        assert r.status_code == 404 and "no job" in r.json()["error"], (path, r.text)
    assert client.post("/jobs/nope/cancel").status_code == 404


def test_the_token_guards_state_changes(api):
    client, _ = api
    r = client.post("/jobs", json={"source": "office:2"}, headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 401 and r.json()["field"] == "authorization"
    assert client.get("/jobs", headers={"Authorization": ""}).status_code == 200


def test_health_reports_what_is_missing_and_metrics_are_prometheus_text(api):
    client, _ = api
    r = client.get("/health")
    assert r.status_code == 503
    body = r.json()
    assert body["status"] == "degraded" and "fusion" in body["missing"] and body["workers"] == {"detector2d": 0, "detector3d": 0}
    assert "api" in body["services"]
    m = client.get("/metrics")
    assert m.status_code == 200 and re.search(r'^fusemap_http_requests_total\{.*service="api"', m.text, re.M)


def test_a_job_with_no_pipeline_fails_with_its_reason_and_cannot_be_cancelled_after(api):
    client, _ = api
    r = client.post("/jobs", json={"source": "miniroom:1", "options": {"frames": 6, "size": "64x48"}})
    assert r.status_code == 202
    job = r.json()["id"]
    state = wait_state(client, job)
    assert state["state"] == "failed" and "fusion service" in state["error"]
    assert {k: state["frames"][k] for k in ("total", "sent", "fused", "failed")} == {"total": 6, "sent": 4, "fused": 0,
                                                                                 "failed": 0}   # back-pressure: window of 4
    r = client.post(f"/jobs/{job}/cancel")
    assert r.status_code == 409 and "already failed" in r.json()["error"]
    assert client.get(f"/jobs/{job}/evaluation").status_code == 503        # no mapper to ask
    r = client.get(f"/jobs/{job}/map/objects", params={"region": "1,2,3"})
    assert r.status_code == 400 and r.json()["field"] == "region"
    r = client.get(f"/jobs/{job}/map/objects", params={"class": "spaceship"})
    assert r.status_code == 400 and "unknown class" in r.json()["error"]

"""``POST /v1/jobs`` with a body that is not JSON the API can read: 422 naming the body, as
docs/architecture.md says, whether the JSON is malformed, nested deeper than the parser goes, or
not UTF-8 text. The app is called straight through ASGI (no bus: the body is refused before any
route asks the coordinator)."""

from __future__ import annotations

import asyncio

import httpx
import pytest

from fusemap.runtime.settings import ApiSettings, load
from services.api.app import create_app


def post_job(app, body: bytes) -> httpx.Response:
    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://localhost") as c:
            return await c.post("/v1/jobs", content=body, headers={"Content-Type": "application/json"})
    return asyncio.run(go())


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    app = create_app(load(ApiSettings, data_root=tmp_path_factory.mktemp("data")))
    app.state.jobs = app.state.maps = app.state.liveness = None     # no lifespan: no route gets this far
    return app


def nested_objects(depth: int) -> bytes:
    return b'{"a":' * depth + b"1" + b"}" * depth


def nested_arrays(depth: int, closed: bool = True) -> bytes:
    return b"[" * depth + (b"]" * depth if closed else b"")


@pytest.mark.parametrize("body", [nested_objects(10_000), nested_arrays(100_000), nested_arrays(100_000, closed=False),
                                  b'{"source": "office:2", "options": ' + nested_objects(10_000) + b"}"],
                         ids=["objects-10000", "arrays-100000", "unclosed-arrays-100000", "under-options"])
def test_json_nested_too_deeply_is_422_naming_the_body_and_the_nesting(app, body):
    r = post_job(app, body)
    assert r.status_code == 422, r.text
    assert set(r.json()) == {"error", "field"} and r.json()["field"] == "body"
    assert "nested too deeply" in r.json()["error"], r.text


@pytest.mark.parametrize("depth", [50, 500])
def test_json_nested_within_the_parsers_reach_is_422_for_its_shape(app, depth):
    r = post_job(app, nested_arrays(depth))
    assert r.status_code == 422, r.text
    assert r.json() == {"error": "a JSON object is required", "field": "body"}


def test_a_body_that_is_not_utf8_text_is_422_naming_the_body(app):
    r = post_job(app, b"\xff\xfe\x00")
    assert r.status_code == 422, r.text
    assert r.json()["field"] == "body" and "not valid JSON" in r.json()["error"], r.text


def test_the_openapi_document_of_post_jobs_lists_its_statuses_and_the_nesting(app):
    op = app.openapi()["paths"]["/v1/jobs"]["post"]
    assert sorted(op["responses"]) == ["202", "400", "401", "403", "404", "413", "422", "429", "500", "503"]
    assert "job store cannot be written" in op["responses"]["503"]["description"]
    assert "nested too deeply" in op["responses"]["422"]["description"]

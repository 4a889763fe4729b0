"""The API's documentation: every operation of the OpenAPI document declares its answers (a 2xx
with its media types, a schema and, for the routes beyond the job and map models, an example
that fits the schema); and ``/docs`` in a real browser with no network but the API: headless
Chromium (the viewer's browser test's DevTools driver) loads Swagger UI from the API's own files,
renders every operation of the OpenAPI 3.1 document, shows the Authorize button of the bearer
scheme, and fetches nothing from anywhere else."""

from __future__ import annotations

import asyncio
from urllib.parse import urlsplit

import httpx
import pytest

from fusemap.runtime.bus import BusConfig
from fusemap.runtime.settings import ApiSettings, load
from services.api.app import create_app
from tests.conftest import serving

# operation id -> {2xx status: the media types it answers with}; "model" names a JSON answer's schema
ANSWERS = {
    "create_job": {"202": {"application/json": "JobCreated"}},
    "list_jobs": {"200": {"application/json": "JobList"}},
    "get_job": {"200": {"application/json": "JobDetail"}},
    "cancel_job": {"202": {"application/json": "JobCancelled"}},
    "delete_job": {"204": {}},
    "get_map": {"200": {"application/json": "ObjectMapDocument"}},
    "list_objects": {"200": {"application/json": "MapObjectList"}},
    "get_evaluation": {"200": {"application/json": "Evaluation"}},
    "health": {"200": {"application/json": "Health"}},
    "metrics": {"200": {"text/plain": None, "application/openmetrics-text": None}},
    "get_map_ply": {"200": {"application/octet-stream": None}},
    "get_map_glb": {"200": {"model/gltf-binary": None}},
    "get_object": {"200": {"application/json": "MapObjectDetail"}},
    "get_trajectory": {"200": {"application/json": "Trajectory"}},
    "get_evaluation_objects": {"200": {"application/json": "ObjectEvaluation"}},
    "map_events": {"200": {"text/event-stream": None}},
}
# the six GET routes that once declared no answer: each shows an example of it
EXAMPLED = ("get_map_ply", "get_map_glb", "get_object", "get_trajectory", "get_evaluation_objects", "map_events")


@pytest.fixture
def document(tmp_path) -> dict:
    """``GET /openapi.json`` of the app (no bus: the document needs none)."""
    app = create_app(load(ApiSettings, data_root=tmp_path / "data", api_token="t"))

    async def get():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://api") as c:
            return await c.get("/openapi.json")

    r = asyncio.run(get())
    assert r.status_code == 200
    return r.json()


def test_every_operation_declares_its_answers_with_their_media_types(document):
    ops = {op["operationId"]: op for item in document["paths"].values() for op in item.values()}
    assert set(ops) == set(ANSWERS)
    for op_id, op in ops.items():
        ok = {s: r for s, r in op["responses"].items() if s.startswith("2")}
        assert set(ok) == set(ANSWERS[op_id]), op_id
        for status, r in ok.items():
            assert r["description"], (op_id, status)
            content = r.get("content", {})
            assert set(content) == set(ANSWERS[op_id][status]), (op_id, status, set(content))
            for media, model in ANSWERS[op_id][status].items():
                schema = content[media]["schema"]
                assert schema == ({"$ref": f"#/components/schemas/{model}"} if model else schema), (op_id, media)
                assert schema, (op_id, media)
        assert op.get("summary"), op_id


def test_the_exports_are_binary_downloads_and_the_events_a_stream(document):
    ops = {op["operationId"]: op for item in document["paths"].values() for op in item.values()}
    for op_id, kind in (("get_map_ply", "ply"), ("get_map_glb", "glb")):
        ok = ops[op_id]["responses"]["200"]
        (media,) = ok["content"].values()
        assert media["schema"] == {"type": "string", "format": "binary"}
        assert f"-map.{kind}" in ok["headers"]["Content-Disposition"]["description"]
    ply = ops["get_map_ply"]["responses"]["200"]["content"]["application/octet-stream"]["example"]
    assert ply.startswith("ply\nformat binary_little_endian 1.0\n") and "property int object_id" in ply
    events = ops["map_events"]["responses"]["200"]["content"]["text/event-stream"]
    assert events["schema"] == {"type": "string"}
    names = [line.split(": ", 1)[1] for line in events["example"].splitlines() if line.startswith("event: ")]
    assert names == ["snapshot", "progress", "update", "end"]


def test_the_examples_fit_their_schemas(document):
    jsonschema = pytest.importorskip("jsonschema")
    ops = {op["operationId"]: op for item in document["paths"].values() for op in item.values()}
    for op_id in EXAMPLED:
        (media,) = ops[op_id]["responses"]["200"]["content"].values()
        assert "example" in media or media["examples"], op_id
    for op_id in ("get_object", "get_trajectory", "get_evaluation_objects"):
        media = ops[op_id]["responses"]["200"]["content"]["application/json"]
        jsonschema.Draft202012Validator({**media["schema"], "components": document["components"]}).validate(
            media["example"])



@pytest.fixture
def api_url(router, tmp_path, monkeypatch):
    app = create_app(bus=BusConfig(mode="client", connect=[router]), data_root=tmp_path / "data", token="t")
    with serving(app) as url:
        yield url


@pytest.mark.slow
@pytest.mark.parametrize("path", ["/docs", "/v1/docs"])
def test_docs_render_offline_from_the_apis_own_files(api_url, path, tmp_path):
    browser_test = pytest.importorskip("tests.stack.test_viewer_browser")
    binary = browser_test.chromium_binary()
    if binary is None:
        pytest.skip("no chromium on PATH (`make test` installs Debian's chromium)")
    operations = sum(len(item) for item in httpx.get(f"{api_url}/openapi.json").json()["paths"].values())
    browser = browser_test.Browser(binary)
    try:
        browser.goto(api_url + path)
        shown = browser.wait(f"document.querySelectorAll('.opblock').length >= {operations} && "
                             "document.querySelectorAll('.opblock').length", timeout=60)
        assert shown == operations
        assert browser.js("document.querySelector('.info .title').textContent").startswith("FuseMap")
        assert browser.js("!!document.querySelector('.btn.authorize')")                 # the bearer scheme
        assert not browser.js("!!document.querySelector('.errors-wrapper')")            # the 3.1 document read
        hosts = {urlsplit(u).netloc for u in browser.requested_urls() if u.startswith("http")}
        assert hosts == {urlsplit(api_url).netloc}, browser.requested_urls()
        assert not browser.exceptions(), browser.exceptions()
        browser.screenshot(tmp_path / "docs.png")
    finally:
        browser.close()

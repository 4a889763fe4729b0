"""The API's contract with its clients: one error body for every failure, the OpenAPI document
(response models, the error model for 400-503, typed request options, tags, operation ids, the
bearer scheme, only the ``/v1`` paths), the old paths still answering, strict request models,
pagination, the request-size limit, the catch-all 500, CORS, and ``/docs`` from the package's
own files. Each defect of the API issue has its test here (marked "defect").

Most requests go straight to the ASGI app with stand-ins for the coordinator and the mapper (no
bus); the tests of the real coordinator (DELETE, a chunked body) serve the app with uvicorn on a
real router.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re

import httpx
import numpy as np
import pytest

from fusemap.runtime.bus import BusConfig
from fusemap.runtime.wire import map_objects
from fusemap.types import CLASS_LIST
from proto import MapObject, MapSnapshot
from services.api.app import create_app
from services.api.errors import JobNotFound
from fusemap.jobs.model import Job, JobState, SourceKind
from services.api.maps import JobMap
from tests.conftest import coordinating, serving

C = len(CLASS_LIST)
CHAIR, TABLE = CLASS_LIST.index("chair"), CLASS_LIST.index("table")
TOKEN = "s3cret"


def probs(top: int, p: float) -> np.ndarray:
    out = np.full(C, (1 - p) / (C - 1), np.float32)
    out[top] = p
    return out / out.sum()


def a_map() -> JobMap:
    objects = [MapObject(1, np.array([0.0, 0.0, 0.5]), np.array([0.5, 0.5, 1.0]), probs(CHAIR, 0.9), 5, 0, 9),
               MapObject(2, np.array([2.0, 1.0, 0.4]), np.array([1.2, 0.8, 0.8]), probs(TABLE, 0.6), 3, 2, 6),
               MapObject(3, np.array([-1.0, 3.0, 0.2]), np.array([0.3, 0.3, 0.3]), probs(CHAIR, 0.2), 2, 4, 4)]
    snap = MapSnapshot.decode(MapSnapshot("j1", objects, frames=10, complete=True).encode())
    return JobMap(map_objects(snap), snap.frames, snap.complete)


class StandInJobs:
    """The coordinator client's methods over a few jobs made up here (no bus): the HTTP layer's
    contract (paging, filters, bodies) is what these tests check; the served tests at the end and
    tests/integration/test_runner_*.py run the real coordinator."""

    def __init__(self, n_jobs: int = 5):
        self.records = {f"job{i}": Job(id=f"job{i}", source="office:5", source_kind=SourceKind.SYNTHETIC, mode="2d",
                                       options={"frames": 4},
                                       state=JobState.COMPLETED if i % 2 else JobState.RUNNING,
                                       created=1000.0 + i) for i in range(n_jobs)}
        self.created: list[tuple] = []

    def get(self, job_id):
        if job_id not in self.records:
            raise JobNotFound(job_id)
        return self.records[job_id]

    def jobs(self, state=None):
        return sorted((j for j in self.records.values() if state is None or j.state == state), key=lambda j: j.created)

    def create(self, source, mode="fused+propsel", options=None):
        self.created.append((source, mode, options))
        job = Job(id="new1", source=source, source_kind=SourceKind.LIVE, mode=mode, options=options or {})
        self.records[job.id] = job
        return job, "a-bridge-token"

    def cancel(self, job_id):
        return self.get(job_id)


class StandInMaps:
    """One map for every job (no mapper)."""

    def map(self, job_id, owner=None):
        return a_map()


class Liveness:
    def worker_counts(self):
        return {"detector2d": 1, "detector3d": 1}


class Client:
    """Requests straight to the ASGI app (no server, no lifespan: the coordinator and the mapper are stand-ins)."""

    def __init__(self, app):
        self.app = app

    def request(self, method: str, path: str, **kw) -> httpx.Response:
        async def go():
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=self.app, raise_app_exceptions=False),
                                         base_url="http://api") as c:
                return await c.request(method, path, **kw)
        return asyncio.run(go())

    def get(self, path: str, **kw) -> httpx.Response:
        return self.request("GET", path, **kw)

    def post(self, path: str, **kw) -> httpx.Response:
        return self.request("POST", path, **kw)


def make_client(tmp_path, **settings) -> Client:
    from fusemap.runtime.settings import ApiSettings, load
    app = create_app(load(ApiSettings, data_root=tmp_path / "data", api_token=TOKEN, **settings))
    app.state.jobs, app.state.maps, app.state.liveness = StandInJobs(), StandInMaps(), Liveness()
    return Client(app)


@pytest.fixture
def client(tmp_path) -> Client:
    return make_client(tmp_path)


AUTH = {"Authorization": f"Bearer {TOKEN}"}


def is_error_body(r: httpx.Response, status: int, field: str | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json")
    body = r.json()
    assert set(body) == {"error", "field"} and isinstance(body["error"], str) and body["error"], body
    if field is not None:
        assert body["field"] == field, body
    return body


# -- defects -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("prefix", ["", "/v1"])
def test_defect_min_probability_applies_without_a_class(client, prefix):
    r = client.get(f"{prefix}/jobs/job1/map/objects", params={"min_probability": 0.9})
    assert r.status_code == 200
    assert [(o["class"], o["id"]) for o in r.json()["objects"]] == [("chair", 1)]          # the chair at 0.2 is out
    r = client.get(f"{prefix}/jobs/job1/map/objects", params={"min_probability": 0.5})
    assert [o["id"] for o in r.json()["objects"]] == [1, 2]
    r = client.get(f"{prefix}/jobs/job1/map/objects", params={"min_probability": 0.5, "class": "chair"})
    assert [o["id"] for o in r.json()["objects"]] == [1]


@pytest.mark.parametrize("method, path, status, field", [
    ("GET", "/nope", 404, "path"),
    ("GET", "/v1/nope", 404, "path"),
    ("GET", "/jobs/job1/nothing/here", 404, "path"),
    ("PUT", "/jobs", 405, "method"),
    ("PATCH", "/v1/jobs/job1", 405, "method"),
    ("GET", "/v1/jobs/job1/cancel", 405, "method"),
])
def test_defect_unknown_routes_and_methods_get_the_error_body(client, method, path, status, field):
    r = client.request(method, path)
    body = is_error_body(r, status, field)
    assert "detail" not in body
    if status == 405:
        assert r.headers["allow"]


def test_a_405_lists_every_method_of_the_path(client):
    assert client.request("PUT", "/v1/jobs").headers["allow"] == "GET, POST"
    assert client.request("PUT", "/v1/jobs/job1").headers["allow"] == "DELETE, GET"


@pytest.mark.parametrize("body, field", [
    (b"{not json", "body"),
    (b'{"source": "office:5",}', "body"),
    (b"", "body"),
    (b"[1, 2]", "body"),
    (b'"live"', "body"),
    (b"\xff\xfe\x00", "body"),
])
def test_defect_a_malformed_body_names_the_body_not_a_position(client, body, field):
    r = client.post("/v1/jobs", content=body, headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code in (400, 422)
    err = is_error_body(r, r.status_code, field)
    assert not err["field"].isdigit()


def test_defect_openapi_documents_the_error_model_for_every_error_status(client):
    doc = client.get("/openapi.json").json()
    schemas = doc["components"]["schemas"]
    assert "HTTPValidationError" not in schemas and "ValidationError" not in schemas
    assert set(schemas["ErrorBody"]["required"]) == {"error", "field"}
    seen = set()
    for path, item in doc["paths"].items():
        for method, op in item.items():
            for status, r in op["responses"].items():
                if status[0] in "45" and not (path == "/v1/health" and status == "503"):   # degraded: Health
                    seen.add(status)
                    assert r["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorBody"}, \
                        (method, path, status)
            assert "500" in op["responses"], (method, path)
    assert {"400", "401", "403", "404", "409", "413", "422", "500", "503"} <= seen
    create = doc["paths"]["/v1/jobs"]["post"]["responses"]
    assert {"202", "400", "401", "403", "404", "413", "422", "500"} <= set(create)


def test_defect_docs_are_served_from_the_package_not_a_cdn(client):
    for path in ("/docs", "/v1/docs"):
        r = client.get(path)
        assert r.status_code == 200 and "text/html" in r.headers["content-type"]
        html = r.text
        assert "cdn" not in html.lower() and not re.search(r"""(src|href)=["']?https?://""", html)
        assets = re.findall(r"""(?:src|href)=["']([^"']+)["']""", html)
        assert {"/static-docs/swagger-ui-bundle.js", "/static-docs/swagger-ui.css"} <= set(assets)
        assert "url: '/openapi.json'" in html
    js = client.get("/static-docs/swagger-ui-bundle.js")
    assert js.status_code == 200 and len(js.content) > 500_000 and "javascript" in js.headers["content-type"]
    assert b"SwaggerUIBundle" in js.content and b"isOAS31" in js.content    # Swagger UI 5: it reads OpenAPI 3.1
    assert client.get("/static-docs/swagger-ui.css").status_code == 200
    assert client.get("/redoc").status_code == 404                                    # ReDoc needs a CDN: gone


# -- the OpenAPI document -------------------------------------------------------------------------
OPERATIONS = {("post", "/v1/jobs"): "create_job", ("get", "/v1/jobs"): "list_jobs",
              ("get", "/v1/jobs/{job_id}"): "get_job", ("delete", "/v1/jobs/{job_id}"): "delete_job",
              ("post", "/v1/jobs/{job_id}/cancel"): "cancel_job", ("get", "/v1/jobs/{job_id}/map"): "get_map",
              ("get", "/v1/jobs/{job_id}/map/objects"): "list_objects",
              ("get", "/v1/jobs/{job_id}/evaluation"): "get_evaluation", ("get", "/v1/health"): "health",
              ("get", "/v1/metrics"): "metrics"}
MODELS = {"create_job": ("202", "JobCreated"), "list_jobs": ("200", "JobList"), "get_job": ("200", "JobDetail"),
          "cancel_job": ("202", "JobCancelled"), "get_map": ("200", "ObjectMapDocument"),
          "list_objects": ("200", "MapObjectList"), "get_evaluation": ("200", "Evaluation"), "health": ("200", "Health")}


def test_operations_have_short_ids_tags_and_response_models(client):
    doc = client.get("/openapi.json").json()
    ops = {(m, p): op for p, item in doc["paths"].items() for m, op in item.items()}
    for key, op_id in OPERATIONS.items():
        op = ops[key]
        assert op["operationId"] == op_id and op["tags"] and op.get("summary"), key
    for op_id, (status, model) in MODELS.items():
        op = next(o for o in ops.values() if o["operationId"] == op_id)
        assert op["responses"][status]["content"]["application/json"]["schema"] == {"$ref": f"#/components/schemas/{model}"}
    assert "204" in ops[("delete", "/v1/jobs/{job_id}")]["responses"]
    assert "text/plain" in ops[("get", "/v1/metrics")]["responses"]["200"]["content"]
    ids = [o["operationId"] for o in ops.values()]
    assert len(ids) == len(set(ids))
    assert {t["name"] for t in doc["tags"]} >= {"jobs", "maps", "system"}


def test_only_the_versioned_paths_are_documented_and_the_old_ones_still_answer(client):
    doc = client.get("/openapi.json").json()
    assert all(p.startswith("/v1/") for p in doc["paths"])
    for path in ("/jobs", "/v1/jobs", "/jobs/job1", "/v1/jobs/job1", "/jobs/job1/map", "/v1/jobs/job1/map/objects"):
        assert client.get(path).status_code == 200, path
    old = client.post("/jobs", json={"source": "live"}, headers=AUTH)
    new = client.post("/v1/jobs", json={"source": "live"}, headers=AUTH)
    assert old.status_code == new.status_code == 202
    assert old.json()["url"] == f"/jobs/{old.json()['id']}" and new.json()["url"] == f"/v1/jobs/{new.json()['id']}"


def test_the_request_options_are_typed(client):
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    req = schemas["JobRequest"]
    assert req["required"] == ["source"] and req["additionalProperties"] is False
    assert req["properties"]["mode"]["$ref"] == "#/components/schemas/Mode"
    from fusemap.perception.fusion import MODES
    assert schemas["Mode"]["enum"] == list(MODES)
    opts = schemas["JobOptions"]["properties"]
    assert opts["frames"] == {**opts["frames"], "type": "integer", "minimum": 1, "maximum": 2000}
    assert opts["seed"]["minimum"] == 0 and opts["window"]["maximum"] == 64
    assert opts["time"]["$ref"] == "#/components/schemas/TimeOfDay" and opts["size"]["pattern"]
    fusion = schemas["FusionOptions"]["properties"]
    assert fusion["nms_iou"]["exclusiveMinimum"] == 0 and fusion["nms_iou"]["maximum"] == 1
    assert fusion["min_points"]["minimum"] == 1 and fusion["unconfirmed"]["enum"] == ["drop", "downweight"]
    assert fusion["trim_percentile"]["exclusiveMaximum"] == 50 and fusion["propsel_iou"]["exclusiveMinimum"] == 0
    assert {"downweight", "min_score"} <= set(fusion) and schemas["FusionOptions"]["additionalProperties"] is False


def test_the_fusion_options_are_fusion_settings():
    """Every fusion setting is an option, with FusionSettings' own defaults in range."""
    import dataclasses

    from fusemap.perception.fusion import FusionSettings
    from services.api.schemas import FusionOptions
    assert set(FusionOptions.model_fields) == {f.name for f in dataclasses.fields(FusionSettings)}
    defaults = dataclasses.asdict(FusionSettings())
    assert FusionOptions.model_validate(defaults).model_dump(mode="json") == defaults


def test_bearer_auth_is_a_security_scheme_on_the_routes_that_change_state(client):
    doc = client.get("/openapi.json").json()
    assert doc["components"]["securitySchemes"]["bearer"] == {**doc["components"]["securitySchemes"]["bearer"],
                                                               "type": "http", "scheme": "bearer"}
    for (method, path), op in {(m, p): op for p, item in doc["paths"].items() for m, op in item.items()}.items():
        assert ("security" in op) == (method in ("post", "delete")), (method, path)
    is_error_body(client.post("/v1/jobs", json={"source": "live"}), 401, "authorization")
    is_error_body(client.request("DELETE", "/v1/jobs/job1", headers={"Authorization": "Bearer nope"}), 401, "authorization")
    assert client.post("/v1/jobs", json={"source": "live"}, headers=AUTH).status_code == 202


def test_the_document_is_valid_openapi_3_1_and_answers_fit_it(client):
    """What a generated client relies on: the document validates against the OpenAPI 3.1
    meta-schema, and a client that calls operations by their id gets answers that fit the
    document's schema for their status."""
    jsonschema = pytest.importorskip("jsonschema")
    definitions = pytest.importorskip("schemathesis.specs.openapi.definitions")
    doc = client.get("/openapi.json").json()
    jsonschema.Draft202012Validator(definitions.OPENAPI_31).validate(doc)
    api = DocumentClient(client, doc)
    assert api.call("create_job", body={"source": "live", "options": {"window": 2}}, status=202)["state"]
    assert api.call("list_jobs", query={"limit": 2}, status=200)["next_offset"] == 2
    assert api.call("get_job", job_id="job1", status=200)["id"] == "job1"
    assert api.call("list_objects", job_id="job1", query={"class": "chair"}, status=200)["count"] == 2
    api.call("get_map", job_id="job1", status=200)
    api.call("get_job", job_id="nope", status=404)
    api.call("list_objects", job_id="job1", query={"region": "1,2"}, status=400)
    api.call("create_job", body={"source": "live", "options": {"frames": True}}, status=422)
    api.call("create_job", body={"source": "office:5", "mode": "best"}, status=400)


class DocumentClient:
    """A client generated at run time from the OpenAPI document: operations by ``operationId``,
    each answer validated against the document's schema for its status (refs resolved in it)."""

    def __init__(self, client: Client, doc: dict):
        import jsonschema
        self.client, self.doc, self.jsonschema = client, doc, jsonschema
        self.ops = {op["operationId"]: (m, p, op) for p, item in doc["paths"].items() for m, op in item.items()}

    def call(self, op_id: str, *, body=None, query=None, status: int, **path):
        method, template, op = self.ops[op_id]
        url = re.sub(r"\{(\w+)\}", lambda m: str(path[m.group(1)]), template)
        headers = AUTH if op.get("security") else {}
        r = self.client.request(method.upper(), url, json=body, params=query, headers=headers)
        assert r.status_code == status, (op_id, r.status_code, r.text)
        schema = op["responses"][str(status)]["content"]["application/json"]["schema"]
        validator = self.jsonschema.Draft202012Validator({**schema, "components": self.doc["components"]})
        validator.validate(r.json())
        return r.json()


# -- strict requests ------------------------------------------------------------------------------
@pytest.mark.parametrize("body, status, field, words", [
    ({"source": "office:5", "options": {"frames": True}}, 422, "options.frames", "valid integer"),
    ({"source": "office:5", "options": {"frames": 4.5}}, 422, "options.frames", "valid integer"),
    ({"source": "office:5", "options": {"frames": "4"}}, 422, "options.frames", "valid integer"),
    ({"source": "office:5", "options": {"seed": -1}}, 400, "options.seed", "from 0 to"),
    ({"source": "office:5", "options": {"size": "8x8"}}, 400, "options.size", "at least 16"),
    ({"source": "office:5", "options": {"size": "4000x3000"}}, 400, "options.size", "1920x1440"),
    ({"source": "office:5", "options": {"time": "dusk"}}, 400, "options.time", "'day' or 'night'"),
    ({"source": "office:5", "options": {"window": 65}}, 400, "options.window", "from 1 to 64"),
    ({"source": "office:5", "options": {"fusion": {"nms_iou": 0}}}, 400, "options.fusion.nms_iou", "(0, 1]"),
    ({"source": "office:5", "options": {"fusion": {"nms_iou": 1.5}}}, 400, "options.fusion.nms_iou", "(0, 1]"),
    ({"source": "office:5", "options": {"fusion": {"propsel_iou": 0.0}}}, 400, "options.fusion.propsel_iou", "(0, 1]"),
    ({"source": "office:5", "options": {"fusion": {"downweight": -0.1}}}, 400, "options.fusion.downweight", "[0, 1]"),
    ({"source": "office:5", "options": {"fusion": {"min_points": 0}}}, 400, "options.fusion.min_points", "from 1"),
    ({"source": "office:5", "options": {"fusion": {"min_points": 2.5}}}, 422, "options.fusion.min_points", "valid integer"),
    ({"source": "office:5", "options": {"fusion": {"trim_percentile": 50}}}, 400, "options.fusion.trim_percentile", "[0, 50)"),
    ({"source": "office:5", "options": {"fusion": {"min_score": 1.01}}}, 400, "options.fusion.min_score", "[0, 1]"),
    ({"source": "office:5", "options": {"fusion": {"mode": "nope"}}}, 400, "options.fusion.mode", "is not one of"),
    ({"source": "office:5", "mode": "2d", "options": {"fusion": {"mode": "3d"}}}, 400, "options.fusion.mode", "job's mode"),
    ({"source": "office:5", "options": {"fusion": {"unconfirmed": "keep"}}}, 400, "options.fusion", "'drop' or 'downweight'"),
    ({"source": "office:5", "options": {"fusion": {"nms": 0.3}}}, 400, "options.fusion", "unknown fusion option 'nms'"),
    ({"source": "office:5", "options": {"fusion": {"nms_iou": True}}}, 422, "options.fusion.nms_iou", "valid number"),
    ({"source": "office:5", "options": {"fusion": []}}, 422, "options.fusion", "valid dictionary"),
    ({"source": "office:5", "options": {"colour": 1}}, 400, "options", "unknown option"),
    ({"source": "office:5", "priority": 1}, 400, "priority", "unknown key"),
    ({"source": ""}, 400, "source", "1 to 4096 characters"),
    ({"source": "seqs/a\u0000b"}, 400, "source", "control characters"),
    ({"source": "seqs/" + "x" * 256}, 400, "source", "longer than 255 bytes"),
    ({"source": "x" * 5000}, 400, "source", "1 to 4096 characters"),
    ({"source": None}, 422, "source", "valid string"),
    ({"source": "office:5", "mode": 3}, 400, "mode", "is not one of"),
])
def test_strict_request_models(client, body, status, field, words):
    r = client.post("/v1/jobs", json=body, headers=AUTH)
    err = is_error_body(r, status, field)
    assert words in err["error"], err
    assert client.app.state.jobs.created == []


@pytest.mark.parametrize("text, field", [
    ('{"source": "seqs/\\ud800"}', "source"),                      # a lone surrogate: not text a path can hold
    ('{"source": "office:5", "options": {"fusion": {"nms_iou": NaN}}}', "options.fusion.nms_iou"),
    ('{"source": "office:5", "options": {"fusion": {"downweight": Infinity}}}', "options.fusion.downweight"),
    ('{"source": "office:5", "options": {"fusion": {"min_score": -Infinity}}}', "options.fusion.min_score"),
])
def test_non_finite_numbers_and_broken_text_are_refused(client, text, field):
    r = client.post("/v1/jobs", content=text.encode(), headers={**AUTH, "Content-Type": "application/json"})
    is_error_body(r, 400, field)


def test_a_good_request_reaches_the_coordinator_as_given(client):
    body = {"source": "office:5", "mode": "2d", "options": {"frames": 4, "size": "64x48", "seed": 3, "time": "night",
                                                          "fusion": {"nms_iou": 1, "unconfirmed": "drop", "mode": "2d"}}}
    r = client.post("/v1/jobs", json=body, headers=AUTH)
    assert r.status_code == 202, r.text
    (source, mode, options), = client.app.state.jobs.created
    assert (source, mode) == ("office:5", "2d") and options == body["options"] and type(mode) is str
    r = client.post("/v1/jobs", json={"source": "office:5", "options": {"frames": 4.0, "seed": 0.0}}, headers=AUTH)
    assert r.status_code == 202 and client.app.state.jobs.created[-1][2] == {"frames": 4, "seed": 0}   # integral
    r = client.post("/v1/jobs", json={"source": "live"}, headers=AUTH)
    assert client.app.state.jobs.created[-1] == ("live", "fused+propsel", {})


@pytest.mark.parametrize("path, params, field", [
    ("/v1/jobs", {"limit": 0}, "limit"),
    ("/v1/jobs", {"limit": "many"}, "limit"),
    ("/v1/jobs", {"offset": -1}, "offset"),
    ("/v1/jobs", {"state": "lost"}, "state"),
    ("/v1/jobs/job1/map/objects", {"min_probability": "nan"}, "min_probability"),
    ("/v1/jobs/job1/map/objects", {"min_probability": 2}, "min_probability"),
    ("/v1/jobs/job1/map/objects", {"region": "nan,0,0,1,1,1"}, "region"),
    ("/v1/jobs/job1/map/objects", {"region": "-inf,0,0,1,1,1"}, "region"),
    ("/v1/jobs/job1/map/objects", {"region": "1e999,0,0,1,1,1"}, "region"),
    ("/v1/jobs/job1/map/objects", {"region": "1_0,0,0,1,1,1"}, "region"),
    ("/v1/jobs/job1/map/objects", {"region": ""}, "region"),
    ("/v1/jobs/job1/map/objects", {"limit": 0}, "limit"),
])
def test_bad_query_parameters_are_400_naming_them(client, path, params, field):
    is_error_body(client.get(path, params=params), 400, field)


def test_a_job_id_that_cannot_be_one_is_no_such_job(client):
    for path in ("/v1/jobs/-x", "/v1/jobs/a%20b/map", "/v1/jobs/" + "j" * 200):
        is_error_body(client.get(path), 404, "job")


# -- pagination ---------------------------------------------------------------------------------------
def test_jobs_come_a_page_at_a_time(client):
    everything = client.get("/v1/jobs").json()
    assert everything["total"] == 5 and everything["next_offset"] is None and len(everything["jobs"]) == 5
    assert [j["id"] for j in everything["jobs"]] == [f"job{i}" for i in range(5)]           # oldest first
    page = client.get("/v1/jobs", params={"limit": 2}).json()
    assert [j["id"] for j in page["jobs"]] == ["job0", "job1"] and page["next_offset"] == 2
    page = client.get("/v1/jobs", params={"limit": 2, "offset": page["next_offset"]}).json()
    assert [j["id"] for j in page["jobs"]] == ["job2", "job3"] and page["next_offset"] == 4
    last = client.get("/v1/jobs", params={"limit": 2, "offset": 4}).json()
    assert [j["id"] for j in last["jobs"]] == ["job4"] and last["next_offset"] is None and last["total"] == 5
    assert client.get("/v1/jobs", params={"offset": 99}).json()["jobs"] == []
    running = client.get("/jobs", params={"state": "running"}).json()
    assert {j["id"] for j in running["jobs"]} == {"job0", "job2", "job4"} and running["total"] == 3


def test_map_objects_come_a_page_at_a_time(client):
    every = client.get("/v1/jobs/job1/map/objects").json()
    assert (every["count"], every["total"], every["offset"], every["next_offset"]) == (3, 3, 0, None)
    page = client.get("/v1/jobs/job1/map/objects", params={"limit": 2}).json()
    assert [o["id"] for o in page["objects"]] == [1, 2] and (page["count"], page["total"], page["next_offset"]) == (2, 3, 2)
    rest = client.get("/v1/jobs/job1/map/objects", params={"limit": 2, "offset": 2}).json()
    assert [o["id"] for o in rest["objects"]] == [3] and rest["next_offset"] is None
    chairs = client.get("/v1/jobs/job1/map/objects", params={"class": "chair", "limit": 1}).json()
    assert chairs["total"] == 2 and chairs["count"] == 1 and chairs["next_offset"] == 1


# -- limits, failures, CORS -----------------------------------------------------------------------
def test_a_body_over_the_limit_is_413(tmp_path):
    client = make_client(tmp_path, api_max_body_bytes=2048)
    big = {"source": "live", "options": {"fusion": {}}, "pad": "x" * 4000}
    body = is_error_body(client.post("/v1/jobs", json=big, headers=AUTH), 413, "body")
    assert "2048 bytes" in body["error"]
    assert client.post("/v1/jobs", json={"source": "live"}, headers=AUTH).status_code == 202


def test_a_failure_inside_the_api_is_a_500_with_an_id_in_the_log(tmp_path, caplog):
    client = make_client(tmp_path)

    def broken(*_a, **_k):
        raise RuntimeError("the disk is on fire")

    client.app.state.maps.map = broken
    with caplog.at_level(logging.ERROR, logger="fusemap.api"):
        r = client.get("/v1/jobs/job1/map")
    assert r.status_code == 500
    body = r.json()
    assert set(body) == {"error", "field", "id"} and body["error"] == "internal error" and body["field"] == ""
    assert re.fullmatch(r"[0-9a-f]{12}", body["id"])
    (record,) = [rec for rec in caplog.records if rec.name == "fusemap.api"]
    assert record.fields["id"] == body["id"] and "the disk is on fire" in record.fields["error"]
    assert "RuntimeError" in record.fields["traceback"]


def test_a_response_that_breaks_its_model_is_a_500_with_the_error_body(tmp_path):
    client = make_client(tmp_path)
    client.app.state.jobs.records["job1"].state = "limbo"              # not a JobState
    r = client.get("/v1/jobs/job1")
    assert r.status_code == 500 and r.json()["error"] == "internal error" and r.json()["id"]


def test_cors_is_off_by_default_and_set_by_a_setting(tmp_path):
    preflight = {"Origin": "http://viewer.example", "Access-Control-Request-Method": "POST",
                 "Access-Control-Request-Headers": "authorization,content-type"}
    plain = make_client(tmp_path)
    r = plain.get("/v1/jobs", headers={"Origin": "http://viewer.example"})
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
    assert plain.request("OPTIONS", "/v1/jobs", headers=preflight).status_code == 405
    cors = make_client(tmp_path, api_cors_origins="http://viewer.example, http://other.example")
    r = cors.request("OPTIONS", "/v1/jobs", headers=preflight)
    assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "http://viewer.example"
    assert "POST" in r.headers["access-control-allow-methods"]
    assert "authorization" in r.headers["access-control-allow-headers"].lower()
    r = cors.get("/v1/jobs", headers={"Origin": "http://other.example"})
    assert r.headers["access-control-allow-origin"] == "http://other.example"
    r = cors.get("/v1/jobs", headers={"Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in r.headers


# -- the real coordinator, served --------------------------------------------------------------------------
@pytest.fixture
def served(router, tmp_path, monkeypatch):
    from fusemap.runtime.settings import ApiSettings, load
    settings = load(ApiSettings, data_root=tmp_path / "data", api_token=TOKEN, api_max_body_bytes=4096)
    app = create_app(settings, bus=BusConfig(mode="client", connect=[router]))
    bus = BusConfig(mode="client", connect=[router])
    with coordinating(bus, job_stall_timeout=2.0, jobs_state_dir=tmp_path / "state" / "jobs"), serving(app) as url:
        with httpx.Client(base_url=url, timeout=20, headers=AUTH) as c:
            yield c


def test_delete_a_job(served):
    job = served.post("/v1/jobs", json={"source": "live"}).json()["id"]
    is_error_body(served.delete(f"/v1/jobs/{job}", headers={"Authorization": "Bearer wrong"}), 401, "authorization")
    err = is_error_body(served.delete(f"/v1/jobs/{job}"), 409, "job")                   # running: cancel it first
    assert "running" in err["error"]
    assert served.post(f"/v1/jobs/{job}/cancel").status_code == 202
    r = served.delete(f"/v1/jobs/{job}")
    assert r.status_code == 204 and r.content == b""
    is_error_body(served.get(f"/v1/jobs/{job}"), 404, "job")
    is_error_body(served.delete(f"/jobs/{job}"), 404, "job")                             # the old path too
    assert job not in [j["id"] for j in served.get("/v1/jobs").json()["jobs"]]


def test_a_chunked_body_over_the_limit_is_413_and_the_api_goes_on(served):
    def chunks():
        yield b'{"source": "live", "pad": "'
        for _ in range(10):
            yield b"x" * 1000
        yield b'"}'

    r = served.post("/v1/jobs", content=chunks(), headers={"Content-Type": "application/json"})
    is_error_body(r, 413, "body")
    r = served.post("/v1/jobs", content=json.dumps({"source": "live"}).encode() + b" " * 5000,
                    headers={"Content-Type": "application/json"})
    is_error_body(r, 413, "body")
    assert served.post("/v1/jobs", json={"source": "live"}).status_code == 202

"""The API's domain errors become statuses in one place (services.api.app.STATUS) with
``{"error": ..., "field": ...}`` bodies, and the bearer-token check guards state changes."""

from __future__ import annotations

import asyncio
import inspect

import httpx
import pytest
from fastapi import Depends

from services.api import deps, errors
from services.api.app import STATUS, create_app, status_of
from services.api.errors import (
    BadRequest, BadSequence, CoordinatorDown, JobConflict, JobNotFound, MapperBusy, MapperDown, MapUnavailable,
    NoGroundTruth, RequestError, SourceNotFound, SourceRefused, StoreUnavailable, TooManyJobs, Unauthorised,
)

CASES = [
    (BadRequest("options.frames", "must be an integer from 1 to 2000"), 400, "options.frames", "must be an integer from 1 to 2000"),
    (Unauthorised(), 401, "authorization", "a valid 'Authorization: Bearer <token>' header is required"),
    (SourceRefused(), 403, "source", "paths outside the data root are refused"),
    (JobNotFound("nope"), 404, "job", "no job 'nope'"),
    (SourceNotFound("seqs/missing"), 404, "source", "no sequence 'seqs/missing' under the data root"),
    (JobConflict("abc", "failed"), 409, "job", "job abc is already failed"),
    (NoGroundTruth(), 409, "job", "this job's source has no ground truth"),
    (BadSequence("seqs is not a recognised sequence"), 422, "source", "seqs is not a recognised sequence"),
    (TooManyJobs(4, 4), 429, "jobs", "4 jobs are queued or running, the most this stack runs at once "
                                      "(FUSEMAP_JOBS_MAX_ACTIVE=4); wait for one to end, or cancel one"),
    (MapUnavailable(), 503, "map", "no map for this job yet (the mapper is down or has not seen the job)"),
    (MapperDown(), 503, "map", "no mapper is up to give this job's map (is the mapper service running?)"),
    (MapperBusy(1.5), 503, "map", "the mapper is up but busy: it did not answer within 1.5 s and no earlier map of "
                                  "this job is kept; try again in 2 s"),
    (CoordinatorDown(), 503, "jobs", "no job coordinator is up to answer (is the coordinator service running?)"),
    (StoreUnavailable("jobs.sqlite3: database is locked"), 503, "jobs", "the job store cannot be written "
     "(jobs.sqlite3: database is locked; FUSEMAP_JOBS_STATE_DIR): nothing was changed, try again"),
]
RETRY_AFTER = {TooManyJobs: "10", MapperBusy: "2", CoordinatorDown: "2", StoreUnavailable: "5"}      # the errors that say when to try again


class Client:
    """Requests straight to the ASGI app (no server, no lifespan, so no bus)."""

    def __init__(self, app):
        self.app = app

    def request(self, method: str, path: str, **kw) -> httpx.Response:
        async def go():
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=self.app), base_url="http://api") as c:
                return await c.request(method, path, **kw)
        return asyncio.run(go())

    def get(self, path: str, **kw) -> httpx.Response:
        return self.request("GET", path, **kw)

    def post(self, path: str, **kw) -> httpx.Response:
        return self.request("POST", path, **kw)


def app_raising(tmp_path, **kw):
    """The API (no lifespan: no bus) with a route that raises CASES[i] and one behind the token."""
    app = create_app(data_root=tmp_path / "data", **kw)

    def boom(i: int):
        raise CASES[i][0]

    app.add_api_route("/raise/{i}", boom)
    app.add_api_route("/guarded", lambda: {"ok": True}, methods=["POST"], dependencies=[Depends(deps.require_token)])
    return Client(app)


def test_every_domain_error_class_has_its_status():
    classes = {c for _, c in inspect.getmembers(errors, inspect.isclass) if issubclass(c, RequestError) and c is not RequestError}
    assert classes == set(STATUS)
    assert {type(e) for e, *_ in CASES} == classes


@pytest.mark.parametrize("i", range(len(CASES)), ids=[type(c[0]).__name__ for c in CASES])
def test_each_domain_error_gets_its_status_and_body(tmp_path, i):
    error, status, field, problem = CASES[i]
    assert status_of(error) == status
    r = app_raising(tmp_path).get(f"/raise/{i}")
    assert r.status_code == status
    assert r.json() == {"error": problem, "field": field}
    assert r.headers.get("retry-after") == RETRY_AFTER.get(type(error))


def test_a_subclass_takes_its_parents_status():
    class Stale(JobConflict):
        pass

    assert status_of(Stale("j", "completed")) == 409


@pytest.mark.parametrize("header, ok", [
    ("Bearer s3cret", True),
    ("Bearer wrong", False),
    ("Bearer s3cre", False),
    ("Bearer s3cret ", False),
    ("bearer s3cret", True),             # the scheme is case-insensitive (RFC 9110, 11.1); issue 30
    ("BEARER s3cret", True),
    ("Basic s3cret", False),
    ("Bearer  s3cret", False),
    ("s3cret", False),
    ("", False),
    (None, False),
    ("Bearer s3crét", False),           # non-ASCII: refused, not a 500
])
def test_the_token_check(tmp_path, header, ok):
    assert deps.token_matches(header, "s3cret") is ok
    client = app_raising(tmp_path, token="s3cret")
    headers = {} if header is None else {"Authorization": header.encode("latin-1")}
    r = client.post("/guarded", headers=headers)
    if ok:
        assert r.status_code == 200 and r.json() == {"ok": True}
    else:
        assert r.status_code == 401
        assert r.json() == {"error": "a valid 'Authorization: Bearer <token>' header is required", "field": "authorization"}


def test_the_token_is_compared_in_constant_time(monkeypatch):
    calls = []
    real = deps.hmac.compare_digest
    monkeypatch.setattr(deps.hmac, "compare_digest", lambda a, b: calls.append((a, b)) or real(a, b))
    assert deps.token_matches("Bearer t", "t") and not deps.token_matches("Bearer u", "t")
    assert calls == [(b"t", b"t"), (b"u", b"t")]


@pytest.mark.parametrize("token", [None, ""])
def test_without_a_token_nothing_is_guarded(tmp_path, monkeypatch, token):
    monkeypatch.delenv("FUSEMAP_API_TOKEN", raising=False)
    r = app_raising(tmp_path, token=token).post("/guarded", headers={"Authorization": "Bearer anything"})
    assert r.status_code == 200


def test_the_token_comes_from_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("FUSEMAP_API_TOKEN", "from-env")
    client = app_raising(tmp_path)
    assert client.post("/guarded").status_code == 401
    assert client.post("/guarded", headers={"Authorization": "Bearer from-env"}).status_code == 200


def test_the_openapi_document_describes_the_json(tmp_path):
    doc = app_raising(tmp_path).get("/openapi.json").json()
    schemas = doc["components"]["schemas"]
    assert "kind" in schemas["JobSummary"]["properties"] and "class" in schemas["MapObjectItem"]["properties"]
    assert {"/v1" + p for p in ("/jobs", "/jobs/{job_id}", "/jobs/{job_id}/cancel", "/jobs/{job_id}/map",
                                "/jobs/{job_id}/map/objects", "/jobs/{job_id}/evaluation", "/health", "/metrics")} <= set(doc["paths"])
    assert doc["paths"]["/v1/jobs/{job_id}/cancel"]["post"]["responses"]["409"]
    created = doc["paths"]["/v1/jobs"]["post"]["responses"]
    assert "Retry-After" in created["429"]["headers"] and "FUSEMAP_JOBS_MAX_ACTIVE" in created["429"]["description"]
    assert "Retry-After" in doc["paths"]["/v1/jobs/{job_id}/map"]["get"]["responses"]["503"]["headers"]
    assert "degraded" in schemas["JobState"]["enum"]
    frames = schemas["FrameCounts"]["properties"]
    assert {"failed", "integrated", "resent", "missing", "failed_seqs", "missing_seqs"} <= set(frames)
    assert "stale" in schemas["ObjectMapDocument"]["properties"] and "stale" in schemas["MapObjectList"]["properties"]

"""The HTTP API (FastAPI on uvicorn): jobs, maps, evaluation, health, metrics.

    python -m services.api.main          # FUSEMAP_API_HOST / FUSEMAP_API_PORT, default 0.0.0.0:8000

Every route is served under ``/v1`` (the versioned API, the only one in the OpenAPI document at
``/openapi.json``) and, as it always was, at the root (``/jobs``...), so existing clients keep
working. ``/docs`` is Swagger UI from the package's own files (``static-docs/``), so it works offline.

Every answer that is not a success is an :class:`~services.api.schemas.ErrorBody`,
``{"error": ..., "field": ...}``: the coordinator's and the map's errors (:data:`STATUS` gives each
its status), a request that fails its model (422 for the JSON's shape, 400 for a value not
allowed), an unknown route (404) or method (405), a body over ``FUSEMAP_API_MAX_BODY_BYTES``
(413), a new job beyond ``FUSEMAP_JOBS_MAX_ACTIVE`` queued or running (429, with
``Retry-After``), and any failure inside the API (500, with the ``id`` it is logged under; never a
bare 500). A map query answers 503 only when no mapper is up, or when the mapper is busy and no
earlier map of the job is kept (then with ``Retry-After``). With ``FUSEMAP_API_TOKEN`` set,
requests that change state need ``Authorization: Bearer TOKEN`` (the OpenAPI ``bearer`` scheme).
``FUSEMAP_API_CORS_ORIGINS`` lets browsers on those origins call the API. A request whose ``Host`` is
not one of ``FUSEMAP_API_TRUSTED_HOSTS`` (default ``localhost``; an IP address always passes) is
answered 400 with ``field`` ``host`` (:mod:`services.api.hosts`: DNS rebinding).

Layout: ``routes/`` (one module per resource), ``deps.py`` (the shared dependencies),
``schemas.py`` (the request model, the answers' builders), ``coordinator_client.py`` (jobs, asked
of the coordinator service), ``maps.py`` (maps, asked of the mapper), ``errors.py`` (the errors;
:data:`STATUS` below gives each its HTTP status). The API runs no job and reads no frame traffic.
"""

from __future__ import annotations

import logging
import os
import time
import traceback
import uuid
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from fastapi import HTTPException as FastAPIHTTPException
from fastapi.openapi.utils import get_openapi
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from fusemap.runtime.bus import BusConfig, open_session
from fusemap.runtime.logs import log_event
from fusemap.runtime.metrics import Metrics
from fusemap.runtime.settings import ApiSettings, load
from proto import keys
from services.api.deps import Liveness
from services.api.coordinator_client import CoordinatorClient
from services.api.errors import (
    BadRequest, BadSequence, CoordinatorDown, JobConflict, JobNotFound, MapperBusy, MapperDown, MapUnavailable,
    NoGroundTruth, RequestError, SourceNotFound, SourceRefused, StoreUnavailable, TooManyJobs, Unauthorised,
)
from services.api.hosts import host_of, is_trusted, refusal
from services.api.maps import MapReader
from services.api.routes import exports, jobs, maps, system, viewer
from services.api.schemas import BAD_VALUE, error_responses

log = logging.getLogger("fusemap.api")

API_PREFIX = "/v1"
ROUTERS = (jobs, maps, system, exports, viewer)           # each module's ``router``, in this order
DOCS_DIR = Path(__file__).resolve().parent / "static-docs"
DOCS_ASSETS = "/static-docs"

# The HTTP status of each domain error: the one place the API's errors become statuses.
STATUS: dict[type[RequestError], int] = {
    BadRequest: 400,
    Unauthorised: 401,
    SourceRefused: 403,
    JobNotFound: 404,
    SourceNotFound: 404,
    JobConflict: 409,
    NoGroundTruth: 409,
    BadSequence: 422,
    TooManyJobs: 429,
    MapUnavailable: 503,
    MapperDown: 503,
    MapperBusy: 503,
    CoordinatorDown: 503,
    StoreUnavailable: 503,
}
# Path parameters as the error body names them (a bad job id is "no such job").
PATH_FIELDS = {"job_id": "job"}


def status_of(error: RequestError) -> int:
    """The status of a domain error (of its nearest listed class; 400 for an unlisted one)."""
    return next((STATUS[c] for c in type(error).__mro__ if c in STATUS), 400)


def error_json(status: int, problem: str, field: str = "", headers: dict[str, str] | None = None,
               **extra: Any) -> JSONResponse:
    """The one error body: ``{"error", "field"}`` (and ``id`` for a 500)."""
    return JSONResponse({"error": problem, "field": field, **extra}, status_code=status, headers=headers)


async def domain_error(_: Request, e: RequestError) -> JSONResponse:
    return error_json(status_of(e), e.problem, e.field, dict(e.headers) if e.headers else None)


def _shape_error(kind: str) -> bool:
    """Errors of the JSON's shape (not JSON, a missing field, the wrong JSON type): 422."""
    return kind in ("missing", "json_invalid") or kind.endswith("_type")


def validation_answer(errors: list[dict[str, Any]]) -> tuple[int, str, str]:
    """(status, field, problem) of a request that failed its models, from its first error: 404
    for a path parameter, 422 for a body of the wrong shape, 400 for a value not allowed."""
    first = errors[0] if errors else {"loc": (), "msg": "invalid request", "type": "value_error"}
    loc, kind = tuple(first.get("loc") or ()), str(first.get("type", ""))
    where, rest = (loc[0], loc[1:]) if loc and loc[0] in ("body", "query", "path", "header", "cookie") else ("body", loc)
    problem = str(first.get("msg") or "invalid request")
    if problem.startswith("Value error, "):
        problem = problem[len("Value error, "):]
    if kind == "json_invalid":
        ctx = first.get("ctx") or {}
        at = f" at character {rest[0]}" if rest and isinstance(rest[0], int) else ""
        return 422, "body", f"the body is not valid JSON: {ctx.get('error', 'JSON decode error')}{at}"
    if where == "path":
        name = str(rest[0]) if rest else ""
        return 404, PATH_FIELDS.get(name, name), f"no such {PATH_FIELDS.get(name, name) or 'resource'}: {problem}"
    field = ".".join(str(x) for x in rest) or where
    if kind == "extra_forbidden":
        problem = f"unknown key {str(rest[-1])!r}" if rest else "unknown key"
    if where == "body" and not rest and kind in ("missing", "model_attributes_type", "dict_type", "model_type"):
        field, problem = "body", ("a JSON object is required" if kind != "missing" else "a JSON body is required")
    status = 422 if where == "body" and _shape_error(kind) and kind != BAD_VALUE else 400
    return status, field, problem


async def bad_request(_: Request, e: RequestValidationError) -> JSONResponse:
    status, field, problem = validation_answer(list(e.errors()))
    return error_json(status, problem, field)


async def http_error(request: Request, e: StarletteHTTPException) -> JSONResponse:
    """Starlette's own answers (no route, method not allowed, a body too large) as the error body."""
    headers = dict(e.headers or {})
    if e.status_code == 404:
        return error_json(404, f"no route {request.url.path!r}", "path", headers)
    if e.status_code == 405:
        headers["Allow"] = ", ".join(allowed_methods(request))
        return error_json(405, f"{request.method} is not allowed on {request.url.path!r}", "method", headers)
    unreadable = unreadable_body(e)
    if unreadable:
        return error_json(422, unreadable, "body", headers)
    field = "body" if e.status_code in (400, 413, 415) else ""
    return error_json(e.status_code, str(e.detail), field, headers)


def unreadable_body(e: StarletteHTTPException) -> str | None:
    """The problem of a JSON body FastAPI could not parse for a reason other than a syntax error:
    it raises those as a 400, "There was an error parsing the body", the reason its cause. Nested
    deeper than Python's parser recurses, or bytes that are not text: both are a body that is not
    JSON the API reads, a 422 like a syntax error. None for any other error."""
    if e.status_code != 400:
        return None
    if isinstance(e.__cause__, RecursionError):
        return "the body is not JSON the API reads: it is nested too deeply (arrays or objects within each other)"
    if isinstance(e.__cause__, UnicodeDecodeError):
        return "the body is not valid JSON: it is not UTF-8 text"
    return None


ROUTE_METHODS = ("DELETE", "GET", "PATCH", "POST", "PUT")


def allowed_methods(request: Request) -> list[str]:
    """Every method some route takes at the request's path (Starlette's 405 names only the first
    route's): each method is tried against the app's routes."""
    routes = request.app.router.routes
    return [m for m in ROUTE_METHODS
            if any(r.matches({**request.scope, "method": m})[0] is Match.FULL for r in routes)]


def internal_error_json(request_id: str) -> JSONResponse:
    return error_json(500, "internal error", "", id=request_id)


def log_internal(scope, e: BaseException) -> str:
    """Logs a failure inside the API with a new id, which the 500's body carries."""
    request_id = uuid.uuid4().hex[:12]
    log_event(log, logging.ERROR, "internal error", id=request_id, method=scope.get("method"), path=scope.get("path"),
              error=f"{type(e).__name__}: {e}", traceback="".join(traceback.format_exception(e)))
    return request_id


async def last_resort(request: Request, e: Exception) -> JSONResponse:
    """Starlette's ServerErrorMiddleware handler: what even the middlewares let through."""
    return internal_error_json(log_internal(request.scope, e))


class CatchAll:
    """ASGI middleware: a request whose handling raises is answered 500 with the error body and the
    id its log line has; nothing answers a bare 500. (After a response has started, it can only
    log.)"""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def tracking(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking)
        except Exception as e:  # noqa: BLE001 - the API's last line: log, answer, go on
            request_id = log_internal(scope, e)
            if not started:
                await internal_error_json(request_id)(scope, receive, send)


class BodyLimit:
    """ASGI middleware: a request body over ``max_bytes`` is answered 413 (by its Content-Length
    before it is read, or as it is read when it comes chunked)."""

    def __init__(self, app, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    def problem(self) -> str:
        return f"the request body is larger than {self.max_bytes} bytes"

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = next((v for k, v in scope.get("headers", ()) if k == b"content-length"), None)
        if length is not None and (not length.strip().isdigit() or int(length) > self.max_bytes):
            bad = not length.strip().isdigit()
            response = (error_json(400, "Content-Length must be a number of bytes", "content-length") if bad
                        else error_json(413, self.problem(), "body"))
            return await response(scope, receive, send)
        seen = 0

        async def limited():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise FastAPIHTTPException(413, self.problem())   # FastAPI passes its own through as it is
            return message

        await self.app(scope, limited, send)


class TrustedHosts:
    """ASGI middleware: a request whose ``Host`` is not one the API answers to
    (``FUSEMAP_API_TRUSTED_HOSTS``, :mod:`services.api.hosts`) is answered 400 with the error body,
    ``field`` ``host``, before any other layer sees it (DNS rebinding: docs/security.md)."""

    def __init__(self, app, patterns: list[str]):
        self.app, self.patterns = app, patterns

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        header = Headers(scope=scope).get("host")
        host = host_of(header)
        if host is not None and is_trusted(host, self.patterns):
            return await self.app(scope, receive, send)
        await error_json(400, refusal(header), "host")(scope, receive, send)


async def count_requests(request: Request, call_next):
    t0 = time.perf_counter()
    response = await call_next(request)
    path = getattr(request.scope.get("route"), "path", "unmatched")
    metrics: Metrics = request.app.state.metrics
    metrics.inc("http_requests_total", help="HTTP requests", path=path, status=str(response.status_code))
    metrics.inc("http_request_seconds_total", time.perf_counter() - t0, path=path)
    return response


@asynccontextmanager
async def lifespan(app: FastAPI):
    """The bus session, the API's liveliness token, the coordinator's and the mapper's clients and
    the liveness tracker."""
    state = app.state
    settings: ApiSettings = state.settings
    state.session = open_session(state.bus or settings.bus())
    token = state.session.liveliness().declare_token(keys.alive("api", state.metrics.instance))
    state.jobs = CoordinatorClient(state.session, timeout=settings.api_coordinator_timeout)
    state.maps = MapReader(state.session, **state.map_options)
    state.liveness = Liveness.track(state.session)
    try:
        yield
    finally:
        state.maps.close()
        state.liveness.close()
        token.undeclare()
        state.session.close()


def add_docs(app: FastAPI) -> None:
    """Swagger UI at ``/docs`` (and ``/v1/docs``) from ``static-docs/``: no CDN, so it works offline."""
    app.mount(DOCS_ASSETS, StaticFiles(directory=DOCS_DIR), name="static-docs")

    def docs(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "").rstrip("/")
        return get_swagger_ui_html(openapi_url=root + app.openapi_url, title=f"{app.title} API",
                                   swagger_js_url=f"{root}{DOCS_ASSETS}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{root}{DOCS_ASSETS}/swagger-ui.css",
                                   swagger_favicon_url=f"{root}{DOCS_ASSETS}/favicon-32x32.png",
                                   swagger_ui_parameters={"persistAuthorization": True})

    for path in ("/docs", API_PREFIX + "/docs"):
        app.add_api_route(path, docs, methods=["GET"], include_in_schema=False, response_class=HTMLResponse)


def with_common_errors(app: FastAPI) -> dict[str, Any]:
    """The OpenAPI document with the one error body everywhere: FastAPI's 422 ``{detail: [...]}``
    becomes ErrorBody (and goes where no body is taken: only a body's shape is a 422), and every
    operation documents what any route may answer: 404 with a path parameter (no such job), 400
    with a query (a value not allowed), 413 with a body (too large), 500."""
    if app.openapi_schema is None:
        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes,
                          tags=app.openapi_tags, separate_input_output_schemas=app.separate_input_output_schemas)
        for item in doc.get("paths", {}).values():
            for op in item.values():
                responses = op.setdefault("responses", {})
                where = {p.get("in") for p in op.get("parameters", [])}
                body = "requestBody" in op
                if "422" in responses and "HTTPValidationError" in str(responses["422"]):
                    del responses["422"]
                statuses = [s for s, given in ((404, "path" in where), (400, "query" in where),
                                               (413, body), (422, body), (500, True)) if given]
                for status, r in error_responses(*statuses).items():
                    responses.setdefault(str(status), {"description": r["description"], "content": {
                        "application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}})
        schemas = doc.get("components", {}).get("schemas", {})
        if "HTTPValidationError" not in str(doc["paths"]):
            schemas.pop("HTTPValidationError", None)
            schemas.pop("ValidationError", None)
        app.openapi_schema = doc
    return app.openapi_schema


def create_app(settings: ApiSettings | None = None, *, bus: BusConfig | None = None,
               data_root: str | os.PathLike | None = None, token: str | None = None,
               map_options: dict[str, Any] | None = None) -> FastAPI:
    """The API app. ``settings`` default to the environment's; the keyword arguments override
    them (``token`` is ``FUSEMAP_API_TOKEN``), ``bus`` replaces the settings' bus configuration and
    ``map_options`` are keyword arguments of the :class:`~services.api.maps.MapReader` (its
    timeouts: tests)."""
    overrides = {k: v for k, v in {"data_root": data_root, "api_token": token}.items() if v is not None}
    if settings is None or overrides:
        base = settings.model_dump(exclude_unset=True) if settings is not None else {}
        settings = load(ApiSettings, **{**base, **overrides})
    Path(settings.data_root).mkdir(parents=True, exist_ok=True)
    # default_response_class=JSONResponse: responses render with json.dumps, as they always have
    # (FastAPI's own default writes the response models with pydantic, which spells floats otherwise)
    app = FastAPI(title="FuseMap", version="0.1.0", lifespan=lifespan, default_response_class=JSONResponse,
                  description="Semantic object maps from RGB-D: jobs, maps, evaluation, health, metrics. "
                              "Every error is an `ErrorBody`. The same routes answer without the `/v1` "
                              "prefix, as they did before it.",
                  docs_url=None, redoc_url=None, generate_unique_id_function=lambda route: route.name,
                  openapi_tags=[{"name": "jobs", "description": "create, list, read, cancel and delete jobs"},
                                {"name": "maps", "description": "a job's map, its objects and its evaluation"},
                                {"name": "system", "description": "health and metrics"}])
    app.state.settings, app.state.bus = settings, bus
    app.state.map_options = dict(map_options or {})
    app.state.metrics = Metrics("api", settings.instance_id())
    # middlewares, innermost first: BodyLimit (the routes read the body through it), CatchAll
    # answers what the routes raise, count_requests counts every answer (500s too), then CORS
    # (its preflight answers need nothing else), and TrustedHosts outermost: no layer answers a
    # host the API does not trust
    app.add_middleware(BodyLimit, max_bytes=settings.api_max_body_bytes)
    app.add_middleware(CatchAll)
    app.middleware("http")(count_requests)
    if settings.cors_origins():
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins(), allow_methods=["GET", "POST", "DELETE"],
                           allow_headers=["Authorization", "Content-Type", "Accept"], max_age=600)
    app.add_middleware(TrustedHosts, patterns=settings.trusted_hosts())
    app.add_exception_handler(RequestError, domain_error)
    app.add_exception_handler(RequestValidationError, bad_request)
    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(Exception, last_resort)
    for module in ROUTERS:
        app.include_router(module.router, prefix=API_PREFIX)
    for module in ROUTERS:                                 # the paths as they were, kept out of the document
        app.include_router(module.router, include_in_schema=False)
    add_docs(app)
    app.openapi = lambda: with_common_errors(app)
    return app

"""The blocking client: :class:`Client`."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx

from fusemap.api_models import (
    Evaluation, Health, JobCancelled, JobCreated, JobDetail, JobList, JobState, JobSummary, MapObjectDetail,
    MapObjectItem, MapObjectList, ObjectEvaluation, ObjectMapDocument, Trajectory,
)
import fusemap.client.calls as calls
from fusemap.client.calls import Call, Region
from fusemap.client.errors import JobTimeout, unreachable
from fusemap.client.events import EventReader, MapEvent
from fusemap.runtime.settings import ClientSettings, load

DEFAULT_URL = "http://127.0.0.1:8000"
POLL_SECONDS = 0.5          # how often wait_for_job asks by default
PAGE = 1000                 # items per page iter_jobs and iter_objects ask for


def auth_headers(token: str | None) -> dict[str, str]:
    """The bearer header of ``token`` (none without one)."""
    return {"Authorization": f"Bearer {token}"} if token else {}


class Client:
    """The FuseMap REST API at ``url``, one method per operation, each answer read into the API's
    own response model (:mod:`fusemap.api_models`); an error answer raises the
    :class:`~fusemap.client.errors.ApiError` of its status, no answer
    :class:`~fusemap.client.errors.ApiUnreachable`.

    ``token`` is sent as ``Authorization: Bearer <token>`` (the API needs it to create, cancel
    and delete jobs when it has one). ``timeout`` is seconds per request; ``transport`` an httpx
    transport (``httpx.MockTransport``, a WSGI app). Use it as a context manager, or call
    :meth:`close`::

        with Client("http://127.0.0.1:8000", token="s3cret") as api:
            job = api.create_job("office:5", options={"frames": 40})
            done = api.wait_for_job(job.id, timeout=600)
            chairs = api.list_objects(job.id, class_="chair").objects
    """

    def __init__(self, url: str = DEFAULT_URL, token: str | None = None, *, timeout: float = 30.0,
                 transport: httpx.BaseTransport | None = None, headers: dict[str, str] | None = None):
        self.url = url.rstrip("/")
        self._http = httpx.Client(base_url=self.url, timeout=timeout, transport=transport,
                                  headers={**auth_headers(token), **(headers or {})})

    @classmethod
    def from_env(cls, **kw) -> "Client":
        """A client of the API ``FUSEMAP_API`` names, with ``FUSEMAP_API_TOKEN`` (as ``fusemap job``)."""
        settings = load(ClientSettings)
        return cls(settings.api, settings.api_token, **kw)

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(self, call: Call):
        try:
            response = self._http.request(call.method, call.path, **call.request_args())
        except httpx.TransportError as e:
            raise unreachable(self.url, e) from None
        return calls.decode(call, response)

    # -- jobs -------------------------------------------------------------------------------------
    def create_job(self, source: str, mode: str | None = None, options: dict[str, Any] | None = None) -> JobCreated:
        """Start a job: a synthetic scene (``office:5``), a sequence path under the data root, or
        ``live``; ``mode`` the pipeline mode (the API's default: fused+propsel); ``options`` the
        source options and ``fusion`` settings (``{"frames": 40, "size": "320x240"}``)."""
        return self._send(calls.create_job(source, mode, options))

    def list_jobs(self, state: JobState | str | None = None, offset: int = 0, limit: int | None = None) -> JobList:
        """One page of the jobs, oldest first (``next_offset`` is the next page's offset)."""
        return self._send(calls.list_jobs(state, offset, limit))

    def iter_jobs(self, state: JobState | str | None = None, page: int = PAGE) -> Iterator[JobSummary]:
        """Every job (in ``state``), oldest first, a page at a time."""
        offset: int | None = 0
        while offset is not None:
            jobs = self.list_jobs(state, offset, page)
            yield from jobs.jobs
            offset = jobs.next_offset

    def get_job(self, job_id: str) -> JobDetail:
        """A job's state and progress."""
        return self._send(calls.get_job(job_id))

    def wait_for_job(self, job_id: str, timeout: float | None = None, poll: float = POLL_SECONDS,
                     on_progress: Callable[[JobDetail], None] | None = None) -> JobDetail:
        """The job once it has ended (completed, degraded, failed or cancelled: check ``state``),
        asked every ``poll`` seconds, ``on_progress`` called with each answer. JobTimeout (with
        the job as it last was) when it has not ended after ``timeout`` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            job = self.get_job(job_id)
            if on_progress is not None:
                on_progress(job)
            if job.state.ended:
                return job
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise JobTimeout(job, timeout)
            time.sleep(poll if left is None else min(poll, left))

    def cancel_job(self, job_id: str) -> JobCancelled:
        """Stop a job that has not ended (Conflict when it has)."""
        return self._send(calls.cancel_job(job_id))

    def delete_job(self, job_id: str) -> None:
        """Forget an ended job and its map (Conflict while it runs: cancel it first)."""
        self._send(calls.delete_job(job_id))

    # -- maps -------------------------------------------------------------------------------------
    def get_map(self, job_id: str) -> ObjectMapDocument:
        """The map as BenchBot's ``object_map`` document (Unavailable while there is none)."""
        return self._send(calls.get_map(job_id))

    def list_objects(self, job_id: str, class_: str | None = None, region: Region | None = None,
                     min_probability: float | None = None, offset: int = 0, limit: int | None = None) -> MapObjectList:
        """A page of the map's objects the filters keep: ``class_`` a class name or synonym,
        ``region`` the box ``x0,y0,z0,x1,y1,z1`` (a string or six numbers) holding the centroid,
        ``min_probability`` of the object's class."""
        return self._send(calls.list_objects(job_id, class_, region, min_probability, offset, limit))

    def iter_objects(self, job_id: str, class_: str | None = None, region: Region | None = None,
                     min_probability: float | None = None, page: int = PAGE) -> Iterator[MapObjectItem]:
        """Every object the filters keep, a page at a time."""
        offset: int | None = 0
        while offset is not None:
            objects = self.list_objects(job_id, class_, region, min_probability, offset, page)
            yield from objects.objects
            offset = objects.next_offset

    def get_object(self, job_id: str, object_id: int) -> MapObjectDetail:
        """One map object, with where it came from (its frames and the branches that saw it)."""
        return self._send(calls.get_object(job_id, object_id))

    def get_evaluation(self, job_id: str) -> Evaluation:
        """OMQ and its parts against the job's ground truth (Conflict when its source has none)."""
        return self._send(calls.get_evaluation(job_id))

    def get_evaluation_objects(self, job_id: str) -> ObjectEvaluation:
        """The evaluation object by object: each ground-truth object matched or missed, each map
        object matched, a false positive, or in a group."""
        return self._send(calls.get_evaluation_objects(job_id))

    def trajectory(self, job_id: str) -> Trajectory:
        """The camera pose of every frame the mapper integrated with one."""
        return self._send(calls.get_trajectory(job_id))

    def map_ply(self, job_id: str, class_: str | None = None, region: Region | None = None,
                min_probability: float | None = None) -> bytes:
        """The map as binary PLY, one box per object the filters keep."""
        return self._send(calls.map_export(job_id, "ply", class_, region, min_probability))

    def map_glb(self, job_id: str, class_: str | None = None, region: Region | None = None,
                min_probability: float | None = None) -> bytes:
        """The map as glTF binary, one named node per object the filters keep."""
        return self._send(calls.map_export(job_id, "glb", class_, region, min_probability))

    def map_events(self, job_id: str) -> Iterator[MapEvent]:
        """The map's server-sent events as they come (:mod:`fusemap.client.events`), until the
        stream ends (the job's ``end`` event, or the API's 20 s per stream)."""
        call = calls.map_events(job_id)
        try:
            with self._http.stream(call.method, call.path, **call.request_args()) as response:
                if response.status_code >= 400:
                    response.read()
                    calls.decode(call, response)
                reader = EventReader()
                for line in response.iter_lines():
                    event = reader.feed(line)
                    if event is not None:
                        yield event
        except httpx.TransportError as e:
            raise unreachable(self.url, e) from None

    # -- the system -------------------------------------------------------------------------------
    def health(self) -> Health:
        """Which services and workers are alive (a degraded stack's 503 is its Health, not an error)."""
        return self._send(calls.health())

    def metrics(self, openmetrics: bool = False) -> str:
        """Every service's metrics as Prometheus text (OpenMetrics with ``openmetrics``)."""
        return self._send(calls.metrics(openmetrics))

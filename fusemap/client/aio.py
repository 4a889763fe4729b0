"""The asyncio client: :class:`AsyncClient`, the same operations as :class:`~fusemap.client.Client`
awaited (a notebook's event loop, an async service)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Awaitable, Callable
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
from fusemap.client.sync import DEFAULT_URL, PAGE, POLL_SECONDS, auth_headers
from fusemap.runtime.settings import ClientSettings, load


class AsyncClient:
    """The FuseMap REST API at ``url``, awaited: each method is :class:`~fusemap.client.Client`'s,
    with the same arguments, answers and exceptions. ``transport`` may be
    ``httpx.ASGITransport(app)`` (the API app in the same process)::

        async with AsyncClient("http://127.0.0.1:8000") as api:
            job = await api.create_job("office:5", options={"frames": 40})
            done = await api.wait_for_job(job.id, timeout=600)
    """

    def __init__(self, url: str = DEFAULT_URL, token: str | None = None, *, timeout: float = 30.0,
                 transport: httpx.AsyncBaseTransport | None = None, headers: dict[str, str] | None = None):
        self.url = url.rstrip("/")
        self._http = httpx.AsyncClient(base_url=self.url, timeout=timeout, transport=transport,
                                       headers={**auth_headers(token), **(headers or {})})

    @classmethod
    def from_env(cls, **kw) -> "AsyncClient":
        """A client of the API ``FUSEMAP_API`` names, with ``FUSEMAP_API_TOKEN``."""
        settings = load(ClientSettings)
        return cls(settings.api, settings.api_token, **kw)

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _send(self, call: Call):
        try:
            response = await self._http.request(call.method, call.path, **call.request_args())
        except httpx.TransportError as e:
            raise unreachable(self.url, e) from None
        return calls.decode(call, response)

    # -- jobs -------------------------------------------------------------------------------------
    async def create_job(self, source: str, mode: str | None = None,
                         options: dict[str, Any] | None = None) -> JobCreated:
        return await self._send(calls.create_job(source, mode, options))

    async def list_jobs(self, state: JobState | str | None = None, offset: int = 0,
                        limit: int | None = None) -> JobList:
        return await self._send(calls.list_jobs(state, offset, limit))

    async def iter_jobs(self, state: JobState | str | None = None, page: int = PAGE) -> AsyncIterator[JobSummary]:
        offset: int | None = 0
        while offset is not None:
            jobs = await self.list_jobs(state, offset, page)
            for job in jobs.jobs:
                yield job
            offset = jobs.next_offset

    async def get_job(self, job_id: str) -> JobDetail:
        return await self._send(calls.get_job(job_id))

    async def wait_for_job(self, job_id: str, timeout: float | None = None, poll: float = POLL_SECONDS,
                           on_progress: Callable[[JobDetail], Awaitable[None] | None] | None = None) -> JobDetail:
        """As :meth:`Client.wait_for_job`; ``on_progress`` may be a plain or an async function."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            job = await self.get_job(job_id)
            if on_progress is not None:
                shown = on_progress(job)
                if asyncio.iscoroutine(shown):
                    await shown
            if job.state.ended:
                return job
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise JobTimeout(job, timeout)
            await asyncio.sleep(poll if left is None else min(poll, left))

    async def cancel_job(self, job_id: str) -> JobCancelled:
        return await self._send(calls.cancel_job(job_id))

    async def delete_job(self, job_id: str) -> None:
        await self._send(calls.delete_job(job_id))

    # -- maps -------------------------------------------------------------------------------------
    async def get_map(self, job_id: str) -> ObjectMapDocument:
        return await self._send(calls.get_map(job_id))

    async def list_objects(self, job_id: str, class_: str | None = None, region: Region | None = None,
                           min_probability: float | None = None, offset: int = 0,
                           limit: int | None = None) -> MapObjectList:
        return await self._send(calls.list_objects(job_id, class_, region, min_probability, offset, limit))

    async def iter_objects(self, job_id: str, class_: str | None = None, region: Region | None = None,
                           min_probability: float | None = None, page: int = PAGE) -> AsyncIterator[MapObjectItem]:
        offset: int | None = 0
        while offset is not None:
            objects = await self.list_objects(job_id, class_, region, min_probability, offset, page)
            for o in objects.objects:
                yield o
            offset = objects.next_offset

    async def get_object(self, job_id: str, object_id: int) -> MapObjectDetail:
        return await self._send(calls.get_object(job_id, object_id))

    async def get_evaluation(self, job_id: str) -> Evaluation:
        return await self._send(calls.get_evaluation(job_id))

    async def get_evaluation_objects(self, job_id: str) -> ObjectEvaluation:
        return await self._send(calls.get_evaluation_objects(job_id))

    async def trajectory(self, job_id: str) -> Trajectory:
        return await self._send(calls.get_trajectory(job_id))

    async def map_ply(self, job_id: str, class_: str | None = None, region: Region | None = None,
                      min_probability: float | None = None) -> bytes:
        return await self._send(calls.map_export(job_id, "ply", class_, region, min_probability))

    async def map_glb(self, job_id: str, class_: str | None = None, region: Region | None = None,
                      min_probability: float | None = None) -> bytes:
        return await self._send(calls.map_export(job_id, "glb", class_, region, min_probability))

    async def map_events(self, job_id: str) -> AsyncIterator[MapEvent]:
        call = calls.map_events(job_id)
        try:
            async with self._http.stream(call.method, call.path, **call.request_args()) as response:
                if response.status_code >= 400:
                    await response.aread()
                    calls.decode(call, response)
                reader = EventReader()
                async for line in response.aiter_lines():
                    event = reader.feed(line)
                    if event is not None:
                        yield event
        except httpx.TransportError as e:
            raise unreachable(self.url, e) from None

    # -- the system -------------------------------------------------------------------------------
    async def health(self) -> Health:
        return await self._send(calls.health())

    async def metrics(self, openmetrics: bool = False) -> str:
        return await self._send(calls.metrics(openmetrics))

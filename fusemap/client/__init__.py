"""A client of the FuseMap REST API (httpx): :class:`Client` blocks, :class:`AsyncClient` awaits.

Each method is one operation of the API's OpenAPI document, its answer read into the API's own
response model (:mod:`fusemap.api_models`), its error answers raised as the
:class:`~fusemap.client.errors.ApiError` of their status. ``docs/client.md`` shows it in use::

    from fusemap.client import Client, NotFound

    with Client("http://127.0.0.1:8000") as api:
        job = api.create_job("office:5", options={"frames": 40})
        done = api.wait_for_job(job.id, timeout=600)
        print(done.state, api.get_evaluation(job.id).OMQ)
"""

from fusemap.client.aio import AsyncClient
from fusemap.client.errors import (
    ApiError, ApiUnreachable, BadRequest, ClientError, Conflict, Forbidden, JobTimeout, NotFound, ServerError,
    TooManyJobs, Unauthorized, Unavailable, UnexpectedAnswer,
)
from fusemap.client.events import MapEvent
from fusemap.client.sync import DEFAULT_URL, Client

__all__ = [
    "DEFAULT_URL", "ApiError", "ApiUnreachable", "AsyncClient", "BadRequest", "Client", "ClientError", "Conflict",
    "Forbidden", "JobTimeout", "MapEvent", "NotFound", "ServerError", "TooManyJobs", "Unauthorized", "Unavailable",
    "UnexpectedAnswer",
]

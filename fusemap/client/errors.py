"""What the client raises: the API's error answers as exceptions, and the failures around them.

Every error answer of the API is an :class:`~fusemap.api_models.ErrorBody` (``error``, ``field``,
and ``id`` for a 500); :func:`error_from` turns one into the :class:`ApiError` subclass of its
status, the one a caller catches::

    ClientError
    ├── ApiError                  an error answer: status, error, field (id, retry_after); also 405
    │   ├── BadRequest            400, 413, 422: a value not allowed, a body too large or of the wrong shape
    │   ├── Unauthorized          401: a request that changes state without the API's bearer token
    │   ├── Forbidden             403: a sequence path outside the data root
    │   ├── NotFound              404: no such job, object, sequence or route
    │   ├── Conflict              409: not in the job's state (cancel an ended job), or no ground truth
    │   ├── TooManyJobs           429: the API runs its most jobs at once; retry_after seconds
    │   ├── ServerError           500 and other 5xx: a failure inside the API (id: its log line)
    │   └── Unavailable           503: no map to give yet, no mapper up, the mapper busy; retry_after
    ├── ApiUnreachable            no answer: refused, unreachable, timed out
    ├── UnexpectedAnswer          a success status whose body is not the documented one
    └── JobTimeout                wait_for_job's deadline passed (also a TimeoutError)
"""

from __future__ import annotations

import json

import httpx
from pydantic import ValidationError

from fusemap.api_models import ErrorBody, JobDetail


class ClientError(Exception):
    """Anything :class:`fusemap.client.Client` raises."""


class ApiError(ClientError):
    """An error answer of the API: its HTTP ``status`` and the ErrorBody's ``error`` (what is
    wrong) and ``field`` (the request field at fault, ``""`` for none); ``id`` names the server's
    log line of a 500; ``retry_after`` is the Retry-After header in seconds (None without one)."""

    def __init__(self, status: int, error: str, field: str = "", id: str | None = None,
                 retry_after: float | None = None):
        self.status, self.error, self.field, self.id, self.retry_after = status, error, field, id, retry_after
        where = f"{field}: " if field else ""
        super().__init__(f"{status} {where}{error}")


class BadRequest(ApiError):
    """400, 413 or 422: a value out of range or not one of the choices, an unknown key, a body
    too large, not JSON or of the wrong type; ``field`` names it (``options.frames``, ``region``)."""


class Unauthorized(ApiError):
    """401: the request changes state and has no valid ``Authorization: Bearer <token>``."""


class Forbidden(ApiError):
    """403: a sequence path outside the data root."""


class NotFound(ApiError):
    """404: no such job, map object, sequence or route."""


class Conflict(ApiError):
    """409: the job cannot do this in its state (cancel an ended job, delete a running one), or
    its source has no ground truth (an evaluation)."""


class TooManyJobs(ApiError):
    """429: as many jobs are queued or running as the API runs at once; try again after
    ``retry_after`` seconds."""


class ServerError(ApiError):
    """500 (or another 5xx but 503): a failure inside the API, logged there under ``id``."""


class Unavailable(ApiError):
    """503: no map to give (the mapper has none for the job, or none is up), or the mapper is
    busy; ``retry_after`` seconds when trying again soon may help."""


STATUS_ERRORS: dict[int, type[ApiError]] = {
    400: BadRequest, 413: BadRequest, 422: BadRequest, 401: Unauthorized, 403: Forbidden, 404: NotFound,
    409: Conflict, 429: TooManyJobs, 500: ServerError, 503: Unavailable,
}


class ApiUnreachable(ClientError):
    """No answer from the API at ``url``: the connection was refused or timed out. ``reason`` is
    the transport's words."""

    def __init__(self, url: str, reason: str):
        self.url, self.reason = url, reason
        super().__init__(f"cannot reach the API at {url} ({reason})")


def unreachable(url: str, e: httpx.TransportError) -> ApiUnreachable:
    """The ApiUnreachable of a transport failure, naming its kind (ConnectError, ReadTimeout)."""
    return ApiUnreachable(url, f"{type(e).__name__}: {e}" if str(e) else type(e).__name__)


class UnexpectedAnswer(ClientError):
    """A success status whose body is not what the API documents for it (another server at the
    address, or a proxy's page): the ``status`` and the start of the ``body``."""

    def __init__(self, status: int, body: str, why: str):
        self.status, self.body = status, body
        super().__init__(f"unexpected answer ({status}): {why}; body: {body[:200]!r}")


class JobTimeout(ClientError, TimeoutError):
    """The job had not ended when ``wait_for_job``'s deadline passed: ``job`` is its last state."""

    def __init__(self, job: JobDetail, timeout: float):
        self.job, self.timeout = job, timeout
        super().__init__(f"job {job.id} still {job.state.value} after {timeout:g} s")


def retry_after(response: httpx.Response) -> float | None:
    """The Retry-After header in seconds (None when absent or an HTTP date)."""
    value = response.headers.get("retry-after")
    try:
        return max(float(value), 0.0) if value is not None else None
    except ValueError:
        return None


def error_from(response: httpx.Response) -> ApiError:
    """The exception for an error answer: its ErrorBody read (a body that is not one, as from a
    proxy, becomes the ``error`` as text, ``field`` empty)."""
    try:
        body = ErrorBody.model_validate_json(response.content)
        error, field, id_ = body.error, body.field, body.id
    except (ValidationError, json.JSONDecodeError, UnicodeDecodeError):
        error = response.text.strip()[:500] or response.reason_phrase or "no body"
        field, id_ = "", None
    status = response.status_code
    cls = STATUS_ERRORS.get(status) or (ServerError if status >= 500 else ApiError)
    return cls(status, error, field, id_, retry_after(response))

"""Requests about jobs that cannot be served, in the jobs' own terms (never an HTTP status).

Each names the request field at fault and the problem, and has a wire ``code``: the coordinator
answers a refused request with a ``proto.ErrorReply`` of that code, and :func:`error_of_reply`
turns the reply back into the same error on the other side (the API, which gives each class its
HTTP status).
"""

from __future__ import annotations


class RequestError(Exception):
    """A request that cannot be served: the field at fault and the problem."""

    field = ""
    code = "bad_request"
    headers: dict[str, str] | None = None          # what an HTTP answer carries (Retry-After)

    def __init__(self, problem: str, field: str | None = None):
        if field is not None:
            self.field = field
        self.problem = problem
        super().__init__(f"{self.field}: {problem}")


class BadRequest(RequestError):
    """A bad value in the request (mode, options, a scene, a query parameter)."""

    def __init__(self, field: str, problem: str):
        super().__init__(problem, field)


class JobNotFound(RequestError):
    field = "job"
    code = "not_found"

    def __init__(self, job_id: str):
        self.job_id = job_id
        super().__init__(f"no job {job_id!r}")


class JobConflict(RequestError):
    """The job cannot do this in its state (it has already ended, or it has not)."""

    field = "job"
    code = "conflict"

    def __init__(self, job_id: str, state: str):
        self.job_id, self.state = job_id, str(getattr(state, "value", state))
        super().__init__(f"job {job_id} is already {self.state}")


class SourceRefused(RequestError):
    """A sequence path that escapes the data root."""

    field = "source"
    code = "refused"

    def __init__(self, why: str = ""):
        """``why``: the source service's words (the file that resolves outside, named relative
        to the data root)."""
        super().__init__(f"paths outside the data root are refused: {why}" if why else
                         "paths outside the data root are refused")


class SourceNotFound(RequestError):
    field = "source"
    code = "source_not_found"

    def __init__(self, source: str):
        super().__init__(f"no sequence {source!r} under the data root")


class BadSequence(RequestError):
    """A path under the data root that is not a readable sequence."""

    field = "source"
    code = "bad_sequence"

    def __init__(self, problem: str):
        super().__init__(problem)


class TooManyJobs(RequestError):
    """A new job while the most jobs allowed at once are queued or running."""

    field = "jobs"
    code = "too_many_jobs"

    def __init__(self, active: int, limit: int, retry_after: int = 10):
        self.active, self.limit = active, limit
        self.headers = {"Retry-After": str(retry_after)}
        super().__init__(f"{active} jobs are queued or running, the most this stack runs at once "
                         f"(FUSEMAP_JOBS_MAX_ACTIVE={limit}); wait for one to end, or cancel one")


class CoordinatorDown(RequestError):
    """No job coordinator answered: nobody can create or report jobs."""

    field = "jobs"
    code = "unavailable"

    def __init__(self, problem: str = "no job coordinator is up to answer (is the coordinator service running?)",
                 retry_after: int = 2):
        self.headers = {"Retry-After": str(retry_after)}
        super().__init__(problem)


class StoreUnavailable(RequestError):
    """The coordinator's job store cannot be written (a full disk, a lock held elsewhere, a
    read-only volume): the request changed nothing; try again later."""

    field = "jobs"
    code = "store_unavailable"

    def __init__(self, problem: str, retry_after: int = 5):
        self.headers = {"Retry-After": str(retry_after)}
        super().__init__(f"the job store cannot be written ({problem}; FUSEMAP_JOBS_STATE_DIR): nothing was "
                         f"changed, try again")


# the error of each wire code the coordinator answers with, and the Retry-After its answer carries
_BY_CODE = {c.code: c for c in (JobNotFound, JobConflict, SourceRefused, SourceNotFound, BadSequence, TooManyJobs,
                                CoordinatorDown, StoreUnavailable)}
_RETRY_AFTER = {TooManyJobs: "10", CoordinatorDown: "2", StoreUnavailable: "5"}


def error_of_reply(code: str, field: str, message: str) -> RequestError:
    """The RequestError a coordinator's ErrorReply stands for (its message kept word for word)."""
    cls = _BY_CODE.get(code)
    err = RequestError.__new__(cls) if cls is not None else BadRequest.__new__(BadRequest)
    RequestError.__init__(err, message, field)
    if cls in _RETRY_AFTER:
        err.headers = {"Retry-After": _RETRY_AFTER[cls]}
    return err

"""The API's errors: what went wrong in the jobs' and the maps' terms, never an HTTP status.

The job errors are the coordinator's own (:mod:`fusemap.jobs.errors`, the same classes on both
sides of the bus); the ones only the API raises are here. Each names the request field at fault
and the problem; ``services.api.app`` maps each class to its status code
(``services.api.app.STATUS``) and answers ``{"error": problem, "field": field}``, with the
error's ``headers`` (``Retry-After`` where trying again later helps).
"""

from __future__ import annotations

from fusemap.jobs.errors import (  # noqa: F401  (the routes raise and the app maps them from here)
    BadRequest, BadSequence, CoordinatorDown, JobConflict, JobNotFound, RequestError, SourceNotFound, SourceRefused,
    StoreUnavailable, TooManyJobs,
)


class Unauthorised(RequestError):
    """A request that changes state without the API's bearer token."""

    field = "authorization"

    def __init__(self):
        super().__init__("a valid 'Authorization: Bearer <token>' header is required")


class NoGroundTruth(RequestError):
    """An evaluation of a job whose source has no ground truth."""

    field = "job"

    def __init__(self):
        super().__init__("this job's source has no ground truth")


class MapUnavailable(RequestError):
    """No map for the job (the mapper is down or has not seen it)."""

    field = "map"

    def __init__(self, problem: str = "no map for this job yet (the mapper is down or has not seen the job)"):
        super().__init__(problem)


class MapperDown(MapUnavailable):
    """The mapper instance that owns the job (or, with no owner named, every mapper instance) holds
    no liveliness token, so nobody can give the map."""

    def __init__(self, owner: str | None = None):
        if owner:
            super().__init__(f"the mapper instance {owner}, which holds this job's map, is not up (restarting? a "
                             "running job is handed to another instance after FUSEMAP_JOBS_OWNER_LOST seconds)")
        else:
            super().__init__("no mapper is up to give this job's map (is the mapper service running?)")


class MapperBusy(MapUnavailable):
    """A mapper is up but did not answer the map query in time, and no earlier map of the job is
    kept to answer with instead: try again after ``Retry-After`` seconds."""

    def __init__(self, waited: float, retry_after: int = 2):
        self.headers = {"Retry-After": str(retry_after)}
        super().__init__(f"the mapper is up but busy: it did not answer within {waited:g} s and no earlier map "
                         f"of this job is kept; try again in {retry_after} s")


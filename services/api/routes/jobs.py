"""``/jobs``: create, list, read, cancel and delete jobs."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Query, Request, Response

from services.api.deps import JobsDep, LivenessDep, MapsDep, require_token
from services.api.errors import BadRequest
from services.api.schemas import (
    JOBS_UNAVAILABLE, JobCancelled, JobCreated, JobDetail, JobList, JobRequest, JobState, error_responses, job_detail, job_summary,
    page_bounds,
)

router = APIRouter(prefix="/jobs", tags=["jobs"])

# A job id as the bus has it: one key chunk (proto.keys); anything else is no job.
JOB_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"
JobId = Annotated[str, Path(pattern=JOB_ID_PATTERN, description="the job's id, as POST /jobs gave it")]
GUARDED = [Depends(require_token)]


def prefix_of(request: Request) -> str:
    """The prefix the request came under ("/v1", or "" for the paths as they were)."""
    path = request.url.path
    return path[: max(path.rfind(router.prefix), 0)]


@router.post("", status_code=202, response_model=JobCreated, dependencies=GUARDED, operation_id="create_job",
             summary="Start a job",
             responses=error_responses(400, 401, 403, 404, 422, 429, 503, descriptions={503: JOBS_UNAVAILABLE}))
def create_job(req: JobRequest, jobs: JobsDep, request: Request) -> JobCreated:
    """Start a job: a synthetic scene, a recorded sequence under the data root, or ``live`` (a
    robot bridge publishes the frames; the answer's ``bridge_token``, given only here, is what
    its end-of-stream must carry). It runs in the background; poll ``GET /jobs/{id}``.
    429 (with ``Retry-After``) while ``FUSEMAP_JOBS_MAX_ACTIVE`` jobs are queued or running."""
    options = req.options.as_dict()
    fusion_mode = options.get("fusion", {}).get("mode")
    if fusion_mode is not None and fusion_mode != req.mode.value:
        raise BadRequest("options.fusion.mode", f"when given, must be the job's mode ({req.mode.value!r}), "
                                                f"not {fusion_mode!r}")
    job, bridge_token = jobs.create(req.source, req.mode.value, options)
    return JobCreated(id=job.id, state=job.state, url=f"{prefix_of(request)}/jobs/{job.id}",
                      bridge_token=bridge_token or None)


@router.get("", response_model=JobList, operation_id="list_jobs",
            summary="List the jobs", responses=error_responses(400, 503, descriptions={503: JOBS_UNAVAILABLE}))
def list_jobs(jobs: JobsDep,
              state: Annotated[JobState | None, Query(description="only the jobs in this state")] = None,
              offset: Annotated[int, Query(ge=0, le=10**9, description="jobs to skip")] = 0,
              limit: Annotated[int, Query(ge=1, le=1000, description="most jobs to return")] = 1000) -> JobList:
    """The jobs, oldest first, a page at a time (``next_offset`` is the next page's offset)."""
    every = jobs.jobs(state)
    page = every[offset:offset + limit]
    return JobList(**page_bounds(len(every), offset, limit), jobs=[job_summary(j) for j in page])


@router.get("/{job_id}", response_model=JobDetail, operation_id="get_job",
            summary="A job's state and progress", responses=error_responses(404, 503, descriptions={503: JOBS_UNAVAILABLE}))
def get_job(job_id: JobId, jobs: JobsDep, liveness: LivenessDep) -> JobDetail:
    """A job's state, its frames (total, sent, fused, failed, integrated, resent, missing, and the
    failed and missing seqs), seconds per frame in each stage, late branches, its error (for a
    degraded job: the frames its map lacks), and how many workers of each kind are alive."""
    return job_detail(jobs.get(job_id), liveness.worker_counts())


@router.post("/{job_id}/cancel", status_code=202, response_model=JobCancelled, dependencies=GUARDED,
             operation_id="cancel_job", summary="Cancel a job",
             responses=error_responses(401, 404, 409, 503, descriptions={503: JOBS_UNAVAILABLE}))
def cancel_job(job_id: JobId, jobs: JobsDep) -> JobCancelled:
    """Stop a job that has not ended (409 when it has)."""
    job = jobs.cancel(job_id)
    return JobCancelled(id=job.id, state="cancelling" if job.state == "running" else job.state)


@router.delete("/{job_id}", status_code=204, response_class=Response, dependencies=GUARDED,
               operation_id="delete_job", summary="Delete an ended job and its map",
               responses={204: {"description": "the job and its map are gone"}, **error_responses(401, 404, 409, 503, descriptions={503: JOBS_UNAVAILABLE})})
def delete_job(job_id: JobId, jobs: JobsDep, maps: MapsDep) -> Response:
    """Forget a job that has ended, and have the mapper drop its map (409 while it runs: cancel it
    first)."""
    jobs.delete(job_id)
    maps.forget(job_id)
    return Response(status_code=204)

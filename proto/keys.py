"""Key expressions of the FuseMap bus (all under ``fusemap/``), listed in docs/architecture.md.

Job, worker, service and instance ids are single key chunks: letters, digits, ``-``, ``_`` and
``.``; anything else (``/``, wildcards, ``$``, spaces) is refused so an id can never widen a
subscription or address another job.
"""

from __future__ import annotations

import re

PREFIX = "fusemap"
WORKER_KINDS = ("detector2d", "detector3d")
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def check_id(what: str, value: str) -> str:
    if not isinstance(value, str) or not _ID.match(value):
        raise ValueError(f"{what} must be 1-128 letters, digits, '.', '_' or '-' (starting with a letter or "
                         f"digit), got {value!r}")
    return value


def _kind(kind: str) -> str:
    if kind not in WORKER_KINDS:
        raise ValueError(f"worker kind must be one of {WORKER_KINDS}, got {kind!r}")
    return kind


def frames(job: str) -> str:
    return f"{PREFIX}/jobs/{check_id('job id', job)}/frames"


def fused(job: str) -> str:
    return f"{PREFIX}/jobs/{check_id('job id', job)}/fused"


def map_(job: str) -> str:
    return f"{PREFIX}/jobs/{check_id('job id', job)}/map"


def map_updates(job: str) -> str:
    return f"{PREFIX}/jobs/{check_id('job id', job)}/map/updates"


def control(job: str) -> str:
    """Where a live job's bridge publishes its end-of-stream (with the job's bridge token): read
    by the coordinator alone, which checks it and passes it on to the mapper on :func:`lifecycle`."""
    return f"{PREFIX}/jobs/{check_id('job id', job)}/control"


def lifecycle(job: str) -> str:
    """Where the coordinator publishes a job's ``end-of-stream`` and ``cancel`` to the job's mapper
    and the source: a key of its own, so that only the coordinator's role may put on it (a bridge
    may put a job's frames, and its end-of-stream on :func:`control`, for the coordinator to
    check). A job's start, end and deletion go to its owners on :func:`owner`."""
    return f"{PREFIX}/jobs/{check_id('job id', job)}/lifecycle"


def source_status(job: str) -> str:
    """Where the source service publishes a job's SourceStatus (and answers it as a queryable)."""
    return f"{PREFIX}/jobs/{check_id('job id', job)}/source"


def frame_errors(job: str) -> str:
    """Where fusion publishes a FrameError for each of the job's frames it could not fuse."""
    return f"{PREFIX}/jobs/{check_id('job id', job)}/errors"


def source_open(instance: str) -> str:
    """The queryable of one source-service instance that opens a job's source (a SourceRequest)."""
    return f"{PREFIX}/source/{check_id('instance id', instance)}/open"


def owner(service: str, instance: str) -> str:
    """The queryable of one fusion or mapper instance on which the coordinator hands it a job
    (a ``start`` Control naming it among the job's owners), tells it the job is over (``ended``)
    or has it drop the job (``delete``); it answers :class:`proto.Owned` once done."""
    return f"{PREFIX}/owners/{check_id('service', service)}/{check_id('instance id', instance)}"


def worker(kind: str, worker_id: str) -> str:
    """The liveliness token of a live worker."""
    return f"{PREFIX}/workers/{_kind(kind)}/{check_id('worker id', worker_id)}"


def worker_infer(kind: str, worker_id: str) -> str:
    """The queryable a worker answers frames on."""
    return worker(kind, worker_id) + "/infer"


def workers(kind: str) -> str:
    """Selector of every live worker of a kind (for liveliness subscriptions and gets)."""
    return f"{PREFIX}/workers/{_kind(kind)}/*"


def alive(service: str, instance: str) -> str:
    """The liveliness token of a running service instance."""
    return f"{PREFIX}/alive/{check_id('service', service)}/{check_id('instance id', instance)}"


def alive_of(service: str) -> str:
    """Selector of every live instance of one service (health checks)."""
    return f"{PREFIX}/alive/{check_id('service', service)}/*"


def metrics(service: str, instance: str) -> str:
    """The queryable a service instance answers with its counters as Prometheus text."""
    return f"{PREFIX}/metrics/{check_id('service', service)}/{check_id('instance id', instance)}"


def supervisor(instance: str) -> str:
    """The liveliness token of a stack supervisor (``fusemap up``), and the queryable it answers
    with its processes' state (JSON: pid, alive, restarts, last exit code of each)."""
    return f"{PREFIX}/supervisor/{check_id('instance id', instance)}"


# the job coordinator's queryable: JobCommand in, JobReply or ErrorReply out (one coordinator a stack)
COORDINATOR_JOBS = f"{PREFIX}/coordinator/jobs"
ALL_ALIVE = f"{PREFIX}/alive/*/*"
ALL_WORKERS = f"{PREFIX}/workers/*/*"
ALL_METRICS = f"{PREFIX}/metrics/**"
ALL_SUPERVISORS = f"{PREFIX}/supervisor/*"
ALL_JOB_FRAMES = f"{PREFIX}/jobs/*/frames"
ALL_JOB_FUSED = f"{PREFIX}/jobs/*/fused"
ALL_JOB_CONTROL = f"{PREFIX}/jobs/*/control"
ALL_JOB_LIFECYCLE = f"{PREFIX}/jobs/*/lifecycle"
ALL_JOB_MAPS = f"{PREFIX}/jobs/*/map"
ALL_JOB_MAP_UPDATES = f"{PREFIX}/jobs/*/map/updates"
ALL_JOB_SOURCE = f"{PREFIX}/jobs/*/source"
ALL_JOB_ERRORS = f"{PREFIX}/jobs/*/errors"


def parse_worker(key: str) -> tuple[str, str]:
    """(kind, worker id) of a worker liveliness key; ValueError for any other key."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != PREFIX or parts[1] != "workers":
        raise ValueError(f"not a worker key: {key!r}")
    return _kind(parts[2]), check_id("worker id", parts[3])


def parse_job(key: str) -> str:
    """The job id in a ``fusemap/jobs/{job}/...`` key."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != PREFIX or parts[1] != "jobs":
        raise ValueError(f"not a job key: {key!r}")
    return check_id("job id", parts[2])


def parse_alive(key: str) -> tuple[str, str]:
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != PREFIX or parts[1] != "alive":
        raise ValueError(f"not a liveliness key: {key!r}")
    return check_id("service", parts[2]), check_id("instance id", parts[3])

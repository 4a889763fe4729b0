"""The system: ``/health`` (which services and workers are alive) and ``/metrics``.

``/health`` is honest and fast: a service or worker is present while it holds its liveliness
token (a busy one that answers slowly still does; a dead one does not), never by answering a
query in time. Two parts come from a query, each bounded and asked at once (so the slower
bounds the answer): the restarts, when a stack supervisor (``fusemap up``) holds its token
(at most :data:`SUPERVISOR_TIMEOUT` seconds), and which fusion and mapper instance owns which
running job, from the coordinator's list of running jobs (at most :data:`OWNERS_TIMEOUT`
seconds; null when the coordinator holds no token or does not answer in time).
"""

from __future__ import annotations

import json

from fastapi import APIRouter, Request, Response
from fastapi.responses import PlainTextResponse

from fusemap.runtime.bus import payload_bytes
from fusemap.runtime.metrics import exposition, merge
from proto import OWNER_ROLES, JobCommand, JobReply, ProtoError, keys
from services.api.deps import LivenessDep, MetricsDep, SessionDep
from services.api.schemas import Health

router = APIRouter(tags=["system"])
CORE_SERVICES = ("coordinator", "fusion", "mapper", "source")
SUPERVISOR_TIMEOUT = 0.5          # seconds /health waits for the supervisors' restart counts
OWNERS_TIMEOUT = 0.5              # seconds /health waits for the coordinator's running jobs


def ask_running_jobs(session, services: dict[str, list[str]]):
    """The coordinator asked for its running jobs (the query is sent now; :func:`owners_of`
    reads the answer); None when no coordinator holds a token."""
    if not services.get("coordinator"):
        return None
    return session.get(keys.COORDINATOR_JOBS, payload=JobCommand("list", state="running").encode(),
                       timeout=OWNERS_TIMEOUT)


def owners_of(replies, services: dict[str, list[str]]) -> dict[str, dict[str, list[str]]] | None:
    """Which instance of fusion and of the mapper owns which running job: every live instance
    (``services``, by liveliness token), with [] when it owns none, and an instance no longer
    live that still owns a running job (lost, its jobs not yet handed over); None when the
    coordinator was not asked or did not answer within :data:`OWNERS_TIMEOUT`."""
    if replies is None:
        return None
    records = None
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            records = JobReply.decode(payload_bytes(reply.ok)).jobs
        except (ProtoError, ValueError):
            continue                                 # not the coordinator's answer: left out
        break
    if records is None:
        return None
    out = {role: {i: [] for i in services.get(role, [])} for role in OWNER_ROLES}
    for record in records:
        for role, instance in (record.get("owners") or {}).items():
            if role in out and instance:
                out[role].setdefault(instance, []).append(record["id"])
    return {role: {i: sorted(jobs) for i, jobs in sorted(held.items())} for role, held in out.items()}


def supervised_restarts(session, liveness, asked=None) -> dict[str, dict[str, int]] | None:
    """The restarts of every supervised process, by service then replica, from the live
    supervisors that answer within :data:`SUPERVISOR_TIMEOUT`; None when no supervisor holds a
    token, or none answered in time. ``asked``: the replies of a query already sent
    (:func:`ask_supervisors`)."""
    if not liveness.supervisor_ids():
        return None
    out: dict[str, dict[str, int]] = {}
    answered = False
    for reply in asked if asked is not None else ask_supervisors(session, liveness) or ():
        if reply.ok is None:
            continue
        try:
            processes = json.loads(payload_bytes(reply.ok))["processes"]
            counts = {name: (p["service"], int(p["restarts"])) for name, p in processes.items()}
        except (ValueError, KeyError, TypeError):
            continue                                 # not a supervisor's answer: left out
        answered = True
        for name, (service, n) in counts.items():
            out.setdefault(service, {})[name] = n
    return out if answered else None


def ask_supervisors(session, liveness):
    """The live supervisors asked for their processes (sent now); None when none holds a token."""
    if not liveness.supervisor_ids():
        return None
    return session.get(keys.ALL_SUPERVISORS, timeout=SUPERVISOR_TIMEOUT)


@router.get("/health", response_model=Health, operation_id="health",
            summary="Which services and workers are alive",
            responses={503: {"model": Health, "description": "degraded: a core service or a worker kind is missing"}})
def health(liveness: LivenessDep, session: SessionDep, response: Response) -> Health:
    """Presence by liveliness token; the restarts, when a supervisor answers in time; who owns
    which running job, when the coordinator answers in time (both asked at once)."""
    services = liveness.services.groups()
    workers = liveness.worker_counts()
    jobs_asked = ask_running_jobs(session, services)           # both queries out before either is read
    supervisors_asked = ask_supervisors(session, liveness)
    missing = [s for s in CORE_SERVICES if s not in services]
    ok = not missing and all(workers.values())
    response.status_code = 200 if ok else 503
    restarts = supervised_restarts(session, liveness, supervisors_asked) if supervisors_asked is not None else None
    return Health(status="ok" if ok else "degraded", services=services, workers=workers,
                  missing=missing + [f"{k} workers" for k, n in workers.items() if not n],
                  restarts=restarts, owners=owners_of(jobs_asked, services))


@router.get("/metrics", response_class=PlainTextResponse, operation_id="metrics",
            summary="Metrics of every service", responses={200: {
    "description": "Prometheus text (or OpenMetrics, as Accept asks) from every service and the API",
    "content": {"text/plain": {"schema": {"type": "string"}},
                "application/openmetrics-text": {"schema": {"type": "string"}}}}})
def get_metrics(request: Request, metrics: MetricsDep, session: SessionDep, liveness: LivenessDep):
    """Every service instance's metrics and the API's own, one family per metric: the Prometheus
    text format, or OpenMetrics when the Accept header asks for ``application/openmetrics-text``."""
    replies = [(str(r.ok.key_expr), payload_bytes(r.ok).decode("utf-8", "replace"))
               for r in session.get(keys.ALL_METRICS, timeout=2.0) if r.ok is not None]
    families = merge(replies)
    for kind, n in liveness.worker_counts().items():
        metrics.set("workers", n, kind=kind)
    metrics.set("metrics_replies", len(replies))
    if families.problems:
        metrics.inc("metrics_problems_total", len(families.problems))
    families.add(metrics.collect(), "api")
    body, content_type = exposition(families, request.headers.get("accept"))
    return Response(body, media_type=content_type)

"""The system: ``/health`` (which services and workers are alive) and ``/metrics``.

``/health`` is honest and fast: a service or worker is present while it holds its liveliness
token (a busy one that answers slowly still does; a dead one does not), never by answering a
query in time. Only the restarts come from a query: when a stack supervisor (``fusemap up``)
holds its token, it is asked for at most :data:`SUPERVISOR_TIMEOUT` seconds.
"""

from __future__ import annotations

import json

from fastapi import APIRouter, Request, Response
from fastapi.responses import PlainTextResponse

from fusemap.runtime.bus import payload_bytes
from fusemap.runtime.metrics import exposition, merge
from proto import keys
from services.api.deps import LivenessDep, MetricsDep, SessionDep
from services.api.schemas import Health

router = APIRouter(tags=["system"])
CORE_SERVICES = ("coordinator", "fusion", "mapper", "source")
SUPERVISOR_TIMEOUT = 0.5          # seconds /health waits for the supervisors' restart counts


def supervised_restarts(session, liveness) -> dict[str, dict[str, int]] | None:
    """The restarts of every supervised process, by service then replica, from the live
    supervisors that answer within :data:`SUPERVISOR_TIMEOUT`; None when no supervisor holds a
    token, or none answered in time."""
    if not liveness.supervisor_ids():
        return None
    out: dict[str, dict[str, int]] = {}
    answered = False
    for reply in session.get(keys.ALL_SUPERVISORS, timeout=SUPERVISOR_TIMEOUT):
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


@router.get("/health", response_model=Health, operation_id="health",
            summary="Which services and workers are alive",
            responses={503: {"model": Health, "description": "degraded: a core service or a worker kind is missing"}})
def health(liveness: LivenessDep, session: SessionDep, response: Response) -> Health:
    """Presence by liveliness token; the restarts, when a supervisor answers in time."""
    services = liveness.services.groups()
    workers = liveness.worker_counts()
    missing = [s for s in CORE_SERVICES if s not in services]
    ok = not missing and all(workers.values())
    response.status_code = 200 if ok else 503
    return Health(status="ok" if ok else "degraded", services=services, workers=workers,
                  missing=missing + [f"{k} workers" for k, n in workers.items() if not n],
                  restarts=supervised_restarts(session, liveness))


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

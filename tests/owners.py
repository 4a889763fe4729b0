"""Handing a job to a fusion or mapper instance as the coordinator does (its owner key), for
tests that run a service without the coordinator."""

from __future__ import annotations

from fusemap.runtime.ownership import hand_over
from proto import Control, Owned


def give(session, service, job: str, mode: str = "fused+propsel", token_sha256: str = "", previous: str = "",
         timeout: float = 10.0, **options) -> Owned:
    """Hand ``job`` to ``service`` (a running FusionService or MapperService) with a ``start``
    Control naming it the job's owner (``mode`` and fusion ``options`` as the coordinator puts
    them); returns its :class:`proto.Owned` once it has declared the job's keys."""
    control = Control(job, "start", {"mode": mode, **options}, token_sha256=token_sha256,
                      owners={service.name: service.instance}, previous=previous)
    return hand_over(session, service.name, service.instance, control, timeout)


def tell(session, service, job: str, action: str, timeout: float = 10.0) -> Owned:
    """Tell ``service`` that ``job`` ``ended`` or is to be dropped (``delete``) on its owner key."""
    return hand_over(session, service.name, service.instance, Control(job, action), timeout)

"""Handing a job to a fusion or mapper instance as the coordinator does (its owner key), for
tests that run a service without the coordinator."""

from __future__ import annotations

import time
from typing import NamedTuple

from fusemap.runtime.bus import payload_bytes
from fusemap.runtime.ownership import NotHandedOver, hand_over
from proto import Control, Owned, keys


class Instance(NamedTuple):
    """A fusion or mapper instance by its role (``name``) and id, for :func:`give` and
    :func:`tell` where no service object is at hand (one running in another process)."""
    name: str
    instance: str


def give(session, service, job: str, mode: str = "fused+propsel", token_sha256: str = "", previous: str = "",
         timeout: float = 10.0, **options) -> Owned:
    """Hand ``job`` to ``service`` (a running FusionService or MapperService, or an
    :class:`Instance`) with a ``start`` Control naming it the job's owner (``mode`` and fusion
    ``options`` as the coordinator puts them); returns its :class:`proto.Owned` once it has
    declared the job's keys."""
    control = Control(job, "start", {"mode": mode, **options}, token_sha256=token_sha256,
                      owners={service.name: service.instance}, previous=previous)
    return _ask(session, service, control, timeout)


def tell(session, service, job: str, action: str, timeout: float = 10.0) -> Owned:
    """Tell ``service`` that ``job`` ``ended`` or is to be dropped (``delete``) on its owner key."""
    return _ask(session, service, Control(job, action), timeout)


def _ask(session, service, control: Control, timeout: float) -> Owned:
    """The hand-over, asked again while nobody answers (a service just started: the router may not
    know its owner key yet; the coordinator waits for its liveliness token instead) until
    ``timeout`` seconds have passed; a refusal is raised at once."""
    end = time.monotonic() + timeout
    while True:
        try:
            return hand_over(session, service.name, service.instance, control, max(0.5, min(2.0, end - time.monotonic())))
        except NotHandedOver as e:
            if "did not answer" not in str(e) or time.monotonic() >= end:
                raise
            time.sleep(0.1)


class OwnerKey:
    """What makes a test's stand-in for fusion (or the mapper) an instance the coordinator hands
    jobs to: the service's liveliness token and its owner key, which takes every Control and
    answers :class:`proto.Owned` (the stand-in subscribes what it needs itself). ``jobs``: the
    jobs handed to it and not ended or deleted."""

    def __init__(self, session, service: str = "fusion", instance: str = "standin"):
        self.service, self.instance, self.jobs = service, instance, set()
        self._queryable = session.declare_queryable(keys.owner(service, instance), self._on_control)
        self._token = session.liveliness().declare_token(keys.alive(service, instance))

    def _on_control(self, query) -> None:
        msg = Control.decode(payload_bytes(query))
        if msg.action == "start":
            self.jobs.add(msg.job)
        else:
            self.jobs.discard(msg.job)
        query.reply(keys.owner(self.service, self.instance),
                    Owned(msg.job, self.service, self.instance, msg.action).encode())

    def close(self) -> None:
        self._token.undeclare()
        self._queryable.undeclare()

"""Jobs partitioned over the instances of fusion and the mapper: each instance owns a share.

The coordinator chooses each job's owners when the job starts (:func:`choose_owner`), records
them with the job and hands the job to each owner on its owner key
(:func:`proto.keys.owner`: a ``start`` Control naming the owners, answered with
:class:`proto.Owned` once the owner has declared the job's keys: :func:`hand_over`). An owner
declares only its jobs' keys (subscribers and queryables per job, :class:`JobKeys`), so the
router delivers a job's frames to its fusion and its fused detections to its mapper, and no
other instance hears them. The same key tells an owner that a job is over (``ended``: its
streams are released) or to drop it (``delete``). docs/design-notes.md says why the coordinator
chooses (least loaded, ties by rendezvous hashing) rather than every instance hashing for itself.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from typing import Callable, Iterable, Mapping

from fusemap.runtime.bus import payload_bytes
from fusemap.runtime.logs import log_event
from proto import Control, ErrorReply, Owned, ProtoError, keys

log = logging.getLogger("fusemap.runtime.ownership")

#: the actions an owner key takes
OWNER_ACTIONS = ("start", "ended", "delete")


def rendezvous_score(job: str, instance: str) -> int:
    """The job's affinity to an instance: the highest wins (rendezvous hashing)."""
    return int.from_bytes(hashlib.blake2b(f"{job}\0{instance}".encode(), digest_size=8).digest(), "big")


def choose_owner(job: str, instances: Iterable[str], load: Mapping[str, int] | None = None) -> str | None:
    """The instance to own a new job: the one with the fewest running jobs (``load``), ties broken
    by rendezvous hashing, so that with equal loads the choice is the same wherever it is made
    and moves only the jobs of an instance that left. None when no instance is up."""
    load = load or {}
    live = sorted(set(instances))
    if not live:
        return None
    return min(live, key=lambda i: (load.get(i, 0), -rendezvous_score(job, i)))


class NotHandedOver(RuntimeError):
    """An owner that did not take a Control (no answer in time, or its refusal)."""


def hand_over(session, service: str, instance: str, control: Control, timeout: float) -> Owned:
    """Give ``control`` (start, ended, delete) to one instance of a partitioned service on its
    owner key and wait for its :class:`proto.Owned`; NotHandedOver names what went wrong."""
    problem = f"the {service} instance {instance} did not answer in {timeout:g} s"
    for reply in session.get(keys.owner(service, instance), payload=control.encode(), timeout=timeout):
        try:
            if reply.ok is not None:
                return Owned.decode(payload_bytes(reply.ok))
            problem = f"the {service} instance {instance} refused: {ErrorReply.decode(payload_bytes(reply.err)).message}"
        except (ProtoError, ValueError) as e:
            problem = f"the {service} instance {instance} answered what does not read: {e}"
    raise NotHandedOver(problem)


class JobKeys:
    """An owner's per-job declarations (subscribers, queryables): declared when it takes a job,
    undeclared when it gives the job's streams up or drops it. Thread-safe."""

    def __init__(self):
        self._lock = threading.Lock()
        self._declared: dict[str, dict[str, object]] = {}      # job -> name -> entity

    def declare(self, job: str, name: str, make: Callable[[], object]) -> bool:
        """Declare the job's ``name`` (``make()`` declares it) unless it is declared; True when it was new."""
        with self._lock:
            if name in self._declared.get(job, {}):
                return False
            self._declared.setdefault(job, {})[name] = make()
            return True

    def has(self, job: str, name: str | None = None) -> bool:
        with self._lock:
            held = self._declared.get(job, {})
            return bool(held) if name is None else name in held

    def release(self, job: str, *names: str) -> None:
        """Undeclare the job's ``names`` (every one of the job's when none is named)."""
        with self._lock:
            held = self._declared.get(job, {})
            gone = [held.pop(n) for n in (names or list(held)) if n in held]
            if not held:
                self._declared.pop(job, None)
        for entity in gone:
            _undeclare(entity)

    def jobs(self, name: str | None = None) -> list[str]:
        """The jobs with a declaration (of ``name``, when given), sorted."""
        with self._lock:
            return sorted(j for j, held in self._declared.items() if name is None or name in held)

    def close(self) -> None:
        with self._lock:
            everything = [e for held in self._declared.values() for e in held.values()]
            self._declared.clear()
        for entity in everything:
            _undeclare(entity)


def _undeclare(entity) -> None:
    try:
        entity.undeclare()
    except Exception:                    # a closed session: nothing left to undeclare
        pass


def serve_owner_key(service, on_control: Callable[[Control], int]):
    """Declare the owner key of ``service`` (a :class:`fusemap.runtime.service.Service` of one
    of :data:`proto.OWNER_ROLES`): each Control it gets is checked (an action of
    :data:`OWNER_ACTIONS`; a start must name this instance as the job's owner) and given to
    ``on_control``, which returns the frames the owner holds of the job; the answer is
    :class:`proto.Owned`, or an ErrorReply naming what is wrong (the service goes on)."""
    key = keys.owner(service.name, service.instance)

    def answer(query) -> None:
        try:
            msg = Control.decode(payload_bytes(query))
            if msg.action not in OWNER_ACTIONS:
                raise ProtoError("action", f"{msg.action!r} is not taken on an owner key (one of {OWNER_ACTIONS})")
            if msg.action == "start" and msg.owners.get(service.name) != service.instance:
                raise ProtoError("owners", f"the start names {msg.owners.get(service.name) or 'no'} {service.name} "
                                           f"instance as the job's owner, not {service.instance}")
        except (ProtoError, ValueError) as e:
            service.bad_message(key, e)
            query.reply_err(ErrorReply(str(e), getattr(e, "field", "") or "control").encode())
            return
        try:
            frames = on_control(msg)
        except Exception as e:             # noqa: BLE001 (the owner's failure is the answer; it goes on)
            log_event(service.log, logging.ERROR, "could not take a job's control", job=msg.job, action=msg.action,
                      error=f"{type(e).__name__}: {e}")
            query.reply_err(ErrorReply(f"{type(e).__name__}: {e}", "", "internal").encode())
            return
        query.reply(key, Owned(msg.job, service.name, service.instance, msg.action, frames).encode())

    return service.declare(service.session.declare_queryable(key, answer))

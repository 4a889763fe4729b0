"""Load-balanced requests to the live detector workers of one kind (DESIGN.md's scaling section).

The fusion service sends each frame to one worker of each branch it needs through a
:class:`Dispatcher`; the workers it may choose come from their liveliness tokens
(:func:`fusemap.runtime.liveness.track_workers`).
"""

from __future__ import annotations

import random
import logging
import threading
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field

import zenoh

from fusemap.runtime.bus import payload_bytes
from fusemap.runtime.liveness import track_workers
from proto import keys

log = logging.getLogger("fusemap.runtime.dispatch")


class DispatchError(RuntimeError):
    """A request failed for good: the worker answered with an error, or every try timed out."""

    def __init__(self, message: str, worker: str | None = None, remote: bool = False):
        self.worker, self.remote = worker, remote
        super().__init__(message)


@dataclass
class _Task:
    payload: bytes
    future: Future
    attempts: int = 0
    tried: set = field(default_factory=set)


class Dispatcher:
    """Sends requests to the live workers of one kind, as DESIGN.md's scaling section says.

    Each request goes to the worker with the fewest requests in flight, at most ``max_in_flight``
    per worker, ties broken at random, so that several fusion instances, each seeing only its own
    requests, spread them over the shared workers instead of all picking the same first ones (back-pressure: :meth:`submit` blocks while ``max_pending`` requests wait). A
    request whose reply times out, or whose worker's token goes away, is re-sent to another
    worker, up to ``attempts`` tries in all. A worker's error reply fails the request at once
    (the input was bad; another worker would say the same). Results come back as futures of
    the reply payload; callers deduplicate by (job, seq).
    """

    def __init__(self, session, kind: str, timeout: float = 10.0, max_in_flight: int = 2,
                 attempts: int = 3, max_pending: int = 64):
        self.session, self.kind = session, kind
        self.timeout, self.max_in_flight, self.attempts = timeout, max_in_flight, attempts
        self._cond = threading.Condition()
        self._queue: deque[_Task] = deque()
        self._in_flight: dict[str, dict[int, _Task]] = {}
        self._max_pending = max_pending
        self._closed = False
        self._next_id = 0
        self.stats = {"sent": 0, "retried": 0, "timeouts": 0, "failed": 0, "done": 0}
        self.tracker = track_workers(session, kind, self._worker_changed)
        self._thread = threading.Thread(target=self._run, name=f"dispatch-{kind}", daemon=True)
        self._thread.start()

    # -- public ------------------------------------------------------------------------------
    @property
    def workers(self) -> list[str]:
        return self.tracker.ids(self.kind)

    def submit(self, payload: bytes) -> Future:
        fut: Future = Future()
        with self._cond:
            while len(self._queue) >= self._max_pending and not self._closed:
                self._cond.wait(0.1)
            if self._closed:
                raise RuntimeError("dispatcher is closed")
            self._queue.append(_Task(payload, fut))
            self._cond.notify_all()
        return fut

    def pending(self) -> int:
        """Requests waiting for a free worker (not sent yet)."""
        with self._cond:
            return len(self._queue)

    def in_flight(self) -> dict[str, int]:
        with self._cond:
            return {w: len(t) for w, t in self._in_flight.items()}

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout=2)
        self.tracker.close()
        with self._cond:
            pending = list(self._queue) + [t for ts in self._in_flight.values() for t in ts.values()]
            self._queue.clear()
        for t in pending:
            if not t.future.done():
                t.future.set_exception(DispatchError("dispatcher closed"))

    # -- internals ---------------------------------------------------------------------------
    def _worker_changed(self, kind: str, worker: str, alive: bool) -> None:
        with self._cond:
            if alive:
                self._in_flight.setdefault(worker, {})
            else:
                lost = self._in_flight.pop(worker, {})
                for t in lost.values():               # re-send what the lost worker held
                    if not t.future.done():
                        self.stats["retried"] += 1
                        self._queue.appendleft(t)
                if lost:
                    log.info("worker %s/%s gone with %d requests; re-dispatching", self.kind, worker, len(lost))
            self._cond.notify_all()

    def _pick(self, task: _Task) -> str | None:
        workers = self.tracker.ids(self.kind)
        untried = [w for w in workers if w not in task.tried]
        pool = untried or workers          # a retry waits for a worker it has not tried yet, if any
        free = [w for w in pool if len(self._in_flight.setdefault(w, {})) < self.max_in_flight]
        if not free:
            return None
        return min(free, key=lambda w: (len(self._in_flight[w]), random.random()))


    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closed and (not self._queue or self._pick(self._queue[0]) is None):
                    self._cond.wait(0.05)
                if self._closed:
                    return
                task = self._queue.popleft()
                if task.future.done():                # answered meanwhile by an earlier try
                    continue
                worker = self._pick(task)
                rid = self._next_id
                self._next_id += 1
                self._in_flight[worker][rid] = task
                task.attempts += 1
                task.tried.add(worker)
                self.stats["sent"] += 1
                self._cond.notify_all()
            self._send(worker, rid, task)

    def _send(self, worker: str, rid: int, task: _Task) -> None:
        state = {"answered": False}

        def on_reply(reply) -> None:
            if state["answered"]:
                return
            state["answered"] = True
            if reply.ok is not None:
                self._finish(worker, rid, task, result=payload_bytes(reply.ok))
            else:
                err = payload_bytes(reply.err).decode("utf-8", "replace")
                if err == "Timeout":
                    self._retry(worker, rid, task, "timed out")
                else:
                    self._finish(worker, rid, task, error=DispatchError(err, worker, remote=True))

        def on_done() -> None:
            if not state["answered"]:                 # the worker vanished before answering
                self._retry(worker, rid, task, "no reply")

        try:
            self.session.get(keys.worker_infer(self.kind, worker), zenoh.handlers.Callback(on_reply, on_done),
                             payload=task.payload, timeout=self.timeout)
        except Exception as e:  # a closed session or a bad key: fail this request, keep going
            self._finish(worker, rid, task, error=DispatchError(f"could not send: {e}", worker))

    def _release(self, worker: str, rid: int) -> bool:
        with self._cond:
            held = self._in_flight.get(worker, {}).pop(rid, None) is not None
            self._cond.notify_all()
            return held

    def _finish(self, worker, rid, task, result=None, error=None) -> None:
        self._release(worker, rid)
        if task.future.done():
            return
        if error is not None:
            self.stats["failed"] += 1
            task.future.set_exception(error)
        else:
            self.stats["done"] += 1
            task.future.set_result(result)

    def _retry(self, worker, rid, task, why: str) -> None:
        held = self._release(worker, rid)
        if task.future.done():
            return
        if not held:
            return                                    # already re-queued when the worker went away
        self.stats["timeouts"] += 1
        if task.attempts >= self.attempts:
            self.stats["failed"] += 1
            task.future.set_exception(DispatchError(f"{self.kind} request {why} after {task.attempts} tries", worker))
            return
        log.info("%s request to %s %s; re-dispatching", self.kind, worker, why)
        with self._cond:
            self.stats["retried"] += 1
            self._queue.appendleft(task)
            self._cond.notify_all()


"""Who is alive on the bus, kept current from liveliness tokens.

Two kinds of token say so (:mod:`proto.keys`): every running service holds
``fusemap/alive/{service}/{instance}``, and every detector worker also holds
``fusemap/workers/{kind}/{worker}``. Both are ``fusemap/{what}/{group}/{id}``, so one tracker
serves every use:

- the live workers of one kind, for the fusion service's :class:`~fusemap.runtime.dispatch.Dispatcher`
  (:func:`track_workers` with a kind, then :meth:`LivenessTracker.ids`);
- the live workers of every kind, for the API's job detail and ``/health``
  (:func:`track_workers` without a kind, then :meth:`LivenessTracker.counts`);
- the live instances of every service, for the API's ``/health`` (:func:`track_services`,
  then :meth:`LivenessTracker.groups`).

The subscription asks for history, so tokens declared before the tracker are seen too.
"""

from __future__ import annotations

import logging
import threading
from typing import Callable, Iterable

import zenoh

from proto import keys

log = logging.getLogger("fusemap.runtime.liveness")

#: called with (group, id, alive) after each change: a token appeared (True) or went away (False)
OnChange = Callable[[str, str, bool], None]


class LivenessTracker:
    """The live tokens under one liveliness selector, as ids grouped by the key's group chunk.

    ``parse`` turns a token's key into (group, id) and raises ValueError for keys it does not
    know (logged and ignored). ``on_change`` is called outside the tracker's lock.
    """

    def __init__(self, session, selector: str, parse: Callable[[str], tuple[str, str]],
                 on_change: OnChange | None = None):
        self._put = zenoh.SampleKind.PUT
        self._parse = parse
        self._on_change = on_change
        self._lock = threading.Lock()
        self._live: set[tuple[str, str]] = set()
        self._sub = session.liveliness().declare_subscriber(selector, self._event, history=True)

    def _event(self, sample) -> None:
        try:
            group, ident = self._parse(str(sample.key_expr))
        except ValueError:
            log.warning("ignoring liveliness key %s", sample.key_expr)
            return
        alive = sample.kind == self._put
        with self._lock:
            if alive:
                self._live.add((group, ident))
            else:
                self._live.discard((group, ident))
        if self._on_change:
            self._on_change(group, ident, alive)

    def ids(self, group: str | None = None) -> list[str]:
        """The live ids of one group (a worker kind, a service), or of every group, sorted."""
        with self._lock:
            return sorted({i for g, i in self._live if group is None or g == group})

    def groups(self) -> dict[str, list[str]]:
        """Every group with a live id, and its live ids, sorted."""
        with self._lock:
            out: dict[str, list[str]] = {}
            for g, i in sorted(self._live):
                out.setdefault(g, []).append(i)
            return out

    def counts(self, groups: Iterable[str] = ()) -> dict[str, int]:
        """How many ids are alive in each group: the ``groups`` named (zero included), then any
        other group with a live id."""
        live = self.groups()
        out = {g: len(live.get(g, ())) for g in groups}
        out.update({g: len(ids) for g, ids in live.items() if g not in out})
        return out

    def close(self) -> None:
        self._sub.undeclare()


def track_workers(session, kind: str | None = None, on_change: OnChange | None = None) -> LivenessTracker:
    """The live detector workers of ``kind`` (default: every kind), grouped by kind."""
    selector = keys.workers(kind) if kind is not None else keys.ALL_WORKERS
    return LivenessTracker(session, selector, keys.parse_worker, on_change)


def track_services(session, on_change: OnChange | None = None) -> LivenessTracker:
    """The live instances of every service, grouped by service name."""
    return LivenessTracker(session, keys.ALL_ALIVE, keys.parse_alive, on_change)

"""The API's side of the mapper: a job's map asked on ``fusemap/jobs/{job}/map``, decoded once
per change and kept, so a busy mapper is answered from the last map it gave (``stale``). The
mappers are partitioned by job: only the job's owner declares that key, so the query reaches it
alone; the job's record names the owner, so an owner that is down is named in the 503."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass, field

from fusemap.runtime.liveness import LivenessTracker
from fusemap.runtime.logs import log_event
from fusemap.runtime.wire import map_objects, query_map
from fusemap.types import MapObjects
from proto import MapSnapshot, keys
from services.api.errors import MapperBusy, MapperDown, MapUnavailable

log = logging.getLogger("fusemap.api.maps")


@dataclass(frozen=True)
class JobMap:
    """A job's map as the mapper holds it now. The same JobMap is handed out while the mapper's
    snapshot is unchanged, so its arrays are read-only; ``bodies`` is where the routes keep what
    they made of it (response bodies by their parameters)."""

    objects: MapObjects
    frames: int
    complete: bool
    bodies: dict = field(default_factory=dict, compare=False, repr=False)
    stale: bool = False            # the mapper did not answer in time: the last map it gave, kept


class MapReader:
    """Maps from the mapper. ``query_timeout`` bounds a query when no map of the job is kept,
    ``kept_timeout`` when one is (then a busy mapper is answered from it)."""

    MAPS_KEPT = 32                 # jobs whose last decoded map is kept

    def __init__(self, session, query_timeout: float = 5.0, kept_timeout: float = 1.5):
        self.session, self.query_timeout, self.kept_timeout = session, query_timeout, kept_timeout
        self.lock = threading.Lock()
        # job -> the mapper's last snapshot, its JobMap and (once needed) that map marked stale
        self._maps: dict[str, tuple[bytes, JobMap, JobMap | None]] = {}
        self._mappers = LivenessTracker(session, keys.alive_of("mapper"), keys.parse_alive)

    def mapper_alive(self, owner: str | None = None) -> bool:
        """Whether the mapper instance ``owner`` (None: any mapper instance) holds its liveliness token."""
        live = self._mappers.ids("mapper")
        return owner in live if owner else bool(live)

    def _unavailable(self, answered: bool, waited: float, owner: str | None, took: float) -> MapUnavailable:
        """Why no map came: the mapper said it has none (``answered``), its owner (or every
        mapper) is down, nobody holds the job's map key (the query came back empty well before
        its ``waited`` seconds: no mapper declared it), or the owner is busy."""
        if answered or (self.mapper_alive(owner) and took < waited / 2):
            return MapUnavailable()
        return MapperDown(owner) if not self.mapper_alive(owner) else MapperBusy(waited)

    def _query(self, job_id: str, timeout: float, *options: str) -> tuple[bytes | None, bool, float]:
        t0 = time.monotonic()
        payload, answered = query_map(self.session, job_id, timeout, *options)
        return payload, answered, time.monotonic() - t0

    def snapshot(self, job_id: str, *options: str, owner: str | None = None) -> MapSnapshot:
        """The mapper's snapshot with selector ``options`` (``provenance``, ``trajectory``), asked
        now (nothing kept: the viewer's detail routes). MapUnavailable when the mapper has no map
        for the job, MapperDown when its ``owner`` (the job's mapper instance; None: any) is not
        up, MapperBusy when it did not answer in time."""
        payload, answered, took = self._query(job_id, self.query_timeout, *options)
        if payload is None:
            raise self._unavailable(answered, self.query_timeout, owner, took)
        return MapSnapshot.decode(payload)

    def map(self, job_id: str, owner: str | None = None) -> JobMap:
        """The job's map, from its ``owner`` (the job's mapper instance, for the 503's words). The
        mapper is asked every time; the same snapshot as last time gives the JobMap decoded then. A
        mapper that is alive but does not answer in time is busy: the kept map is given, marked
        ``stale`` (MapperBusy when none is kept)."""
        with self.lock:
            kept = self._maps.get(job_id)
        timeout = self.kept_timeout if kept is not None else self.query_timeout
        payload, answered, took = self._query(job_id, timeout)
        if payload is None:
            if answered or not self.mapper_alive(owner) or kept is None or took < timeout / 2:
                raise self._unavailable(answered, timeout, owner, took)
            return self._stale(job_id, kept)
        if kept is not None and kept[0] == payload:
            return kept[1]
        snap = MapSnapshot.decode(payload)
        objects = map_objects(snap)
        for name in ("centroids", "extents", "probs", "scores", "ids", "observations", "first_seq", "last_seq"):
            getattr(objects, name).setflags(write=False)
        m = JobMap(objects, snap.frames, snap.complete)
        with self.lock:
            self._maps.pop(job_id, None)
            self._maps[job_id] = (payload, m, None)     # the most recently fetched last
            while len(self._maps) > self.MAPS_KEPT:
                del self._maps[next(iter(self._maps))]
        return m

    def forget(self, job_id: str) -> None:
        """Drop the kept map of a deleted job."""
        with self.lock:
            self._maps.pop(job_id, None)

    def _stale(self, job_id: str, kept: tuple) -> JobMap:
        """The kept map marked stale (made once per kept map, so its bodies are kept too)."""
        with self.lock:
            entry = self._maps.get(job_id, kept)
            if entry[2] is None:
                entry = (entry[0], entry[1], dataclasses.replace(entry[1], stale=True, bodies={}))
                if job_id in self._maps:
                    self._maps[job_id] = entry
        log_event(log, logging.DEBUG, "map answered from the kept map: the mapper is busy", job=job_id)
        return entry[2]

    def close(self) -> None:
        self._mappers.close()

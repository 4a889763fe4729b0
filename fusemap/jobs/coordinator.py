"""The job coordinator: every job's lifecycle on the bus, from creation to its end state.

It answers :class:`proto.JobCommand` s (create, get, list, cancel, delete; the API asks them on
``fusemap/coordinator/jobs``), keeps the jobs in a :class:`~fusemap.jobs.store.JobStore`, and runs
each job's :class:`~fusemap.jobs.delivery.Delivery`: it feeds the machine what the bus says (the
source's status and liveliness, fused messages, FrameErrors, the mapper's snapshots) and carries
out its actions (the end-of-stream again, re-send requests to the source, source polls, map
queries, the end state). One ticker thread drives every job; what blocks (a map query, a source
request) runs on small pools, one per kind of work, at most one of each kind in flight per job.

Fusion and the mapper are partitioned by job (:mod:`fusemap.runtime.ownership`): before a job's
source is opened the coordinator chooses the job's owners, one live instance of each (the least
loaded), hands the job to each on its owner key and records them with the job (``owners``). An
owner whose liveliness token is gone for ``owner_lost`` seconds is replaced: its running jobs are
handed to the survivors (a mapper's with the lost one named, so the new owner starts from its
saved map where it can reach it), and the delivery's re-sends bring what the new owner lacks; a
live job's frames cannot come again, so it ends ``degraded`` naming them. An instance that comes
back is handed its running jobs again (fusion holds nothing that must survive), and a mapper is
told to drop the maps of jobs that moved away from it. When a job ends its owners are told
(``ended``), so they release its streams; a deleted job's map is dropped by every mapper that
held it, each confirming on its owner key.

For a scene or a sequence it asks a live instance of the source service (round robin) with a
:class:`proto.SourceRequest`; the source's refusal (a path outside its data root, no such
sequence, a broken one) is the request's error. It publishes a job's ``end-of-stream`` and
``cancel`` on the job's lifecycle key, which no other role may put on, as only it may ask the
owner keys. Every job gets a token: its frames must carry it (the source gets it in its SourceRequest;
fusion checks the SHA-256 that the job's start gives). A ``live`` job's
is handed to its creator once, as the bridge token: the bridge's end-of-stream on the job's
control key counts only with it (compared in constant time) and with a frame count that covers
every frame already fused; any other is refused, counted (``controls_refused_total``, by
reason) and logged. At most ``max_active_jobs`` jobs are queued or running at once;
ended jobs beyond the newest ``retain_jobs``, or ``retain_seconds`` after they ended, are deleted
with their maps. A restarted coordinator has every job of its store; one that had not ended comes
back ``failed`` (:data:`RESTARTED`) and its cancel control is published.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import logging
import secrets
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusemap.jobs import delivery as dv
from fusemap.jobs.delivery import Delivery, Timing
from fusemap.jobs.errors import (
    BadRequest, BadSequence, JobConflict, JobNotFound, SourceNotFound, SourceRefused, StoreUnavailable, TooManyJobs,
)
from fusemap.jobs.model import Job, JobState, SourceKind, job_from_record, job_record
from fusemap.jobs.options import check_request
from fusemap.jobs.store import JobStore
from fusemap.runtime.bus import payload_bytes, publish
from fusemap.runtime.liveness import LivenessTracker
from fusemap.runtime.logs import log_event
from fusemap.runtime.ownership import NotHandedOver, choose_owner, hand_over
from fusemap.runtime.seq_ranges import compact_ranges
from fusemap.runtime.wire import job_control, job_message, query_map
from proto import (
    OWNER_ROLES, Control, ErrorReply, FrameError, FusedProgress, MapSnapshot, ProtoError, SourceRequest, SourceStatus, keys,
)

log = logging.getLogger("fusemap.coordinator")

RESTARTED = "the coordinator restarted while the job was running (its map so far stays with the mapper)"
NO_SOURCE = "no source service is up to render or read the job's source (is the source service running?)"
SAVE_INTERVAL = 0.5                             # seconds between saves of a job whose counters move
TICK = 0.05                                     # seconds between the ticker's rounds
HOUSEKEEPING = 2.0                              # seconds between retention sweeps and deletion checks
HAND_OVER_TIMEOUT = 5.0                         # seconds an owner has to take a job


@dataclass
class Entry:
    """A job the coordinator follows: its record, its delivery, what it has in flight."""

    job: Job
    delivery: Delivery | None = None            # None once ended (or loaded ended)
    querying: bool = False                      # a map query is in flight
    polling: bool = False                       # a source poll is in flight
    busy: set = field(default_factory=set)    # kinds of blocking work in flight (map, poll, resend-N)
    pending: list = field(default_factory=list)   # actions that came while the job was being opened
    token: str = ""                             # the job's: its frames carry it (fusion checks its SHA-256), and
                                                # a live job's bridge its end-of-stream too (the bridge token)
    owner_lost: dict = field(default_factory=dict)   # service -> since when its owner's token is gone


def source_error(reply: ErrorReply, source: str) -> Exception:
    """The request error of the source service's refusal (its ErrorReply code)."""
    if reply.code == "refused":
        return SourceRefused(reply.message)
    if reply.code == "not_found":
        return SourceNotFound(source)
    if reply.code == "bad_sequence":
        return BadSequence(reply.message)
    if reply.code == "bad_request":
        return BadRequest(reply.field or "source", reply.message)
    return RuntimeError(f"the source service could not open the source: {reply.message}")


class JobCoordinator:
    """The jobs: created, followed, cancelled, deleted, kept in a store (``state_dir`` None:
    in memory only). ``source_wait`` is how long a new job waits for a source service to be seen;
    ``source_timeout`` how long the source may take to answer. ``timing`` holds the delivery's
    waits (:class:`~fusemap.jobs.delivery.Timing`); ``map_query_timeout`` bounds each map query;
    ``live_fusion`` is a live job's fusion options where its own do not say (its lag bound and
    keyframe policy: the coordinator service's ``FUSEMAP_LIVE_*`` settings)."""

    def __init__(self, session, state_dir: str | Path | None = None, window: int = 4, timing: Timing | None = None,
                 source_wait: float = 5.0, source_timeout: float = 30.0, max_active_jobs: int = 4,
                 retain_jobs: int = 0, retain_seconds: float = 0.0, map_query_timeout: float = 5.0,
                 metrics=None, store_timeout: float = 10.0, owner_lost: float = 10.0, live_fusion: dict | None = None):
        self.session = session
        # a live job's fusion options where it gives none (its lag bound, keyframes; those off are left out)
        self.live_fusion = {k: v for k, v in (live_fusion or {}).items() if v}
        self.metrics = metrics                  # fusemap.runtime.metrics.Metrics of the service, or None
        self.window, self.timing = window, timing or Timing()
        self.source_wait, self.source_timeout = source_wait, source_timeout
        self.max_active_jobs, self.retain_jobs, self.retain_seconds = max_active_jobs, retain_jobs, retain_seconds
        self.map_query_timeout = map_query_timeout
        self.owner_lost = owner_lost
        self._appeared: set[tuple[str, str]] = set()   # owner instances that came (back): given their jobs again
        self.entries: dict[str, Entry] = {}
        self._opening: dict[str, Entry] = {}   # jobs whose SourceRequest is under way (not listed yet)
        self.lock = threading.RLock()
        self._closing = threading.Event()
        self._housekeeping_busy = threading.Event()
        self._dirty: set[str] = set()
        self._next_source = 0
        self.store = JobStore(state_dir, busy_timeout=store_timeout) if state_dir is not None else None
        self._store_failing = False              # the last background write failed (logged once)
        # what blocks, each kind on its own pool so that none starves another: map queries; source
        # polls and re-send requests; retention and deletion checks
        self.map_pool = ThreadPoolExecutor(8, thread_name_prefix="coordinator-maps")
        self.source_pool = ThreadPoolExecutor(8, thread_name_prefix="coordinator-sources")
        self.housekeeper = ThreadPoolExecutor(1, thread_name_prefix="coordinator-housekeeping")
        self.owner_pool = ThreadPoolExecutor(8, thread_name_prefix="coordinator-owners")
        self._sources = LivenessTracker(session, keys.alive_of("source"), keys.parse_alive)
        self._owners = {role: LivenessTracker(session, keys.alive_of(role), keys.parse_alive, self._instance_changed)
                        for role in OWNER_ROLES}
        self._load()
        self._subs = [session.declare_subscriber(keys.ALL_JOB_FUSED, self._on_fused),
                      session.declare_subscriber(keys.ALL_JOB_SOURCE, self._on_source_status),
                      session.declare_subscriber(keys.ALL_JOB_ERRORS, self._on_frame_error),
                      session.declare_subscriber(keys.ALL_JOB_CONTROL, self._on_bridge_control)]
        self._ticker = threading.Thread(target=self._tick_loop, name="coordinator-ticker", daemon=True)
        self._ticker.start()

    # -- the commands -------------------------------------------------------------------------
    def create(self, source: str, mode: str = "fused+propsel", options: dict | None = None) -> Job:
        """A new job, checked (BadRequest), counted against the cap (TooManyJobs), its source
        opened (the source service's refusal raised as its error)."""
        options = dict(options or {})
        kind = check_request(source, mode, options)
        if kind is SourceKind.LIVE and self.live_fusion:
            options["fusion"] = {**self.live_fusion, **options.get("fusion", {})}
        token = secrets.token_urlsafe(32)
        job = Job(id=uuid.uuid4().hex[:12], source=source, source_kind=kind, mode=mode, options=options,
                  token_sha256=hashlib.sha256(token.encode()).hexdigest())
        entry = Entry(job, token=token)
        self._reserve(entry)
        try:                                # written before anything is started: a store that cannot be
            if self.store is not None:      # written refuses the job (StoreUnavailable) with nothing begun
                self.store.put(job_record(job))
        except StoreUnavailable:
            self._unreserve(job.id)
            raise
        self._assign(entry)                 # its owners hold its keys before any frame is sent
        entry.delivery = Delivery(self.timing, time.monotonic(), live=kind is SourceKind.LIVE)   # its clocks start now
        if kind is SourceKind.LIVE:
            job.state, job.started = JobState.RUNNING, time.time()
            self._add(entry)
            return job
        try:
            self._open_source(entry)
        except BaseException:               # refused: it was never a job
            self._unreserve(job.id)
            self._forget(job.id)
            self._tell_owners(job, "delete")
            raise
        if not job.ended:
            job.state, job.started = JobState.RUNNING, time.time()
        self._add(entry)
        if job.ended:                       # failed at once (no source service): its owners let it go
            self._tell_owners(job, "ended")
        return job

    def bridge_token(self, job_id: str) -> str:
        """The bridge token of a live job ("" for any other): for its creator, once."""
        with self.lock:
            entry = self.entries.get(job_id)
            live = entry is not None and entry.job.source_kind is SourceKind.LIVE
            return entry.token if live else ""

    def get(self, job_id: str) -> Job:
        """A job, also while its source is being opened (a fusion asking for its settings may
        see its first frames then)."""
        with self.lock:
            entry = self.entries.get(job_id) or self._opening.get(job_id)
        if entry is None:
            raise JobNotFound(job_id)
        return entry.job

    def jobs(self, state: JobState | None = None) -> list[Job]:
        """Every job (in ``state``, when given), oldest first."""
        with self.lock:
            jobs = [e.job for e in self.entries.values() if state is None or e.job.state is state]
        return sorted(jobs, key=lambda j: j.created)

    def cancel(self, job_id: str) -> Job:
        """Stop a job that has not ended (JobConflict when it has). Returns the job as the cancel
        left it (a copy, taken before the source can answer): still ``running`` while its stream
        is told to stop (the API says ``cancelling``), else ``cancelled``."""
        with self.lock:
            entry = self.entries.get(job_id)
            if entry is None:
                raise JobNotFound(job_id)
            if entry.job.ended or entry.delivery is None:
                raise JobConflict(job_id, entry.job.state)
            actions = entry.delivery.cancel(time.monotonic())
            ends = [a for a in actions if isinstance(a, dv.End)]
            answer = dataclasses.replace(entry.job, state=ends[0].state if ends else entry.job.state)
        self._carry_out(entry, actions)
        return answer

    def delete(self, job_id: str) -> Job:
        """Forget an ended job (JobConflict while it is queued or running: cancel it first) and
        have the mapper drop its map (a ``delete`` control, sent again until the mapper confirms).
        All or nothing: a store that cannot be written (StoreUnavailable) leaves the job as it was."""
        with self.lock:
            entry = self.entries.get(job_id)
            if entry is None:
                raise JobNotFound(job_id)
            if not entry.job.ended:
                raise JobConflict(job_id, entry.job.state)
        mappers = self._mappers_of(entry.job)
        if self.store is not None:
            self.store.delete(job_id, mappers)
        with self.lock:
            if self.entries.get(job_id) is not entry:          # deleted meanwhile (retention)
                raise JobNotFound(job_id)
            del self.entries[job_id]
            self._dirty.discard(job_id)
        self._tell_owners(entry.job, "delete", mappers)
        log_event(log, logging.INFO, "job deleted", job=job_id)
        return entry.job

    def active_jobs(self) -> int:
        """Jobs queued or running, and those being opened."""
        with self.lock:
            return sum(e.job.state.active for e in self.entries.values()) + len(self._opening)

    # -- owners -------------------------------------------------------------------------------
    def owned(self) -> dict[str, dict[str, list[str]]]:
        """Which instance owns which running job: {service: {instance: [job, ...]}}, every live
        instance listed (with no jobs too)."""
        with self.lock:
            running = [e.job for e in self.entries.values() if e.delivery is not None]
        out = {role: {i: [] for i in self._owners[role].ids(role)} for role in OWNER_ROLES}
        for job in running:
            for role, instance in job.owners.items():
                out.setdefault(role, {}).setdefault(instance, []).append(job.id)
        return out

    def _load_of(self, role: str) -> dict[str, int]:
        """Running jobs per instance of ``role``."""
        with self.lock:
            load: dict[str, int] = {}
            for e in list(self.entries.values()) + list(self._opening.values()):
                owner = e.job.owners.get(role)
                if owner and not e.job.ended:
                    load[owner] = load.get(owner, 0) + 1
            return load

    def _mappers_of(self, job: Job) -> list[str]:
        """The mapper instances that may hold the job's map: its owner and the former ones."""
        return sorted({m for m in (job.owners.get("mapper"), *job.former_mappers) if m})

    def _start_control(self, job: Job, previous: str = "") -> Control:
        options = {"mode": job.mode, **job.options.get("fusion", {})}
        return Control(job.id, "start", options, token_sha256=job.token_sha256, owners=dict(job.owners),
                       previous=previous)

    def _assign(self, entry: Entry) -> None:
        """Choose the new job's owners and hand it to them, waiting up to ``source_wait`` for an
        instance of each to be up (a live job waits for none: its creator is answered at once); a
        service with none up is assigned by the ticker as soon as one is (a source's frames sent
        before are re-sent; a bridge's are lost, and the job says so when it ends)."""
        live = entry.job.source_kind is SourceKind.LIVE
        deadline = time.monotonic() + (0.0 if live else self.source_wait)
        for role in OWNER_ROLES:
            while not self._owners[role].ids(role) and time.monotonic() < deadline and not self._closing.wait(0.05):
                pass
            if not self._hand_to_one(entry, role):
                log_event(log, logging.WARNING, f"no {role} instance took the job yet: it is handed over as soon as "
                                                "one is up", job=entry.job.id)

    def _hand_to_one(self, entry: Entry, role: str, lost: str = "") -> bool:
        """Hand the job to the least loaded live instance of ``role`` that takes it (not ``lost``);
        True when one did, recorded with the job."""
        job = entry.job
        tried: set[str] = set()
        while True:
            candidates = [i for i in self._owners[role].ids(role) if i != lost and i not in tried]
            instance = choose_owner(job.id, candidates, self._load_of(role))
            if instance is None:
                return False
            tried.add(instance)
            with self.lock:
                before = dict(job.owners)
                job.owners[role] = instance
            try:
                hand_over(self.session, role, instance, self._start_control(job, lost if role == "mapper" else ""),
                          HAND_OVER_TIMEOUT)
            except NotHandedOver as e:
                with self.lock:
                    job.owners = before
                log_event(log, logging.WARNING, "an owner did not take the job", job=job.id, service=role,
                          instance=instance, error=str(e))
                continue
            with self.lock:
                if lost and role == "mapper" and lost not in job.former_mappers:
                    job.former_mappers.append(lost)
                self._dirty.add(job.id)
                entry.owner_lost.pop(role, None)
            return True

    def _instance_changed(self, role: str, instance: str, alive: bool) -> None:
        if alive:
            with self.lock:
                self._appeared.add((role, instance))

    def _check_owners(self, now: float) -> None:
        """Hand the running jobs of owners lost for ``owner_lost`` seconds (or never assigned) to
        live instances; give instances that came back their jobs again, and have a mapper drop
        the maps of jobs that moved away from it."""
        with self.lock:
            appeared, self._appeared = self._appeared, set()
            running = [e for e in self.entries.values() if e.delivery is not None]
            moved_from = [(e, m) for e in self.entries.values() for m in e.job.former_mappers]
        for role, instance in appeared:
            for e in running:
                if e.job.owners.get(role) == instance:
                    self._in_flight(self.owner_pool, e, f"again-{role}", self._hand_again, e, role, instance)
            if role == "mapper":
                for e, m in moved_from:
                    if m == instance:
                        self._in_flight(self.owner_pool, e, f"drop-{m}", self._drop_moved, e, m)
        for e in running:
            for role in OWNER_ROLES:
                owner = e.job.owners.get(role, "")
                if owner and owner in self._owners[role].ids(role):
                    e.owner_lost.pop(role, None)
                    continue
                since = e.owner_lost.setdefault(role, now)
                if owner and now - since < self.owner_lost:
                    continue
                self._in_flight(self.owner_pool, e, f"own-{role}", self._move, e, role, owner)

    def _move(self, entry: Entry, role: str, lost: str) -> None:
        """A running job whose owner of ``role`` is lost (or who has none yet) goes to a live instance."""
        if not self._hand_to_one(entry, role, lost):
            return                                         # nobody is up: the next round tries again
        job = entry.job
        if self.metrics is not None and lost:
            self.metrics.inc("jobs_moved_total", role=role, help="running jobs handed to another instance when "
                                                                    "their owner was lost")
        log_event(log, logging.WARNING if lost else logging.INFO,
                  "job moved to another instance: its owner was lost" if lost else "job handed to its owner",
                  job=job.id, service=role, instance=job.owners.get(role), lost=lost)

    def _hand_again(self, entry: Entry, role: str, instance: str) -> None:
        """An owner that came back (it restarted) is handed its running job again."""
        if entry.delivery is None or entry.job.owners.get(role) != instance:
            return
        hand_over(self.session, role, instance, self._start_control(entry.job), HAND_OVER_TIMEOUT)
        log_event(log, logging.INFO, "job handed again to its owner, which came back", job=entry.job.id,
                  service=role, instance=instance)

    def _drop_moved(self, entry: Entry, mapper: str) -> None:
        """A mapper that came back is told to drop the map of a job that moved away from it."""
        hand_over(self.session, "mapper", mapper, Control(entry.job.id, "delete"), HAND_OVER_TIMEOUT)
        with self.lock:
            if mapper in entry.job.former_mappers:
                entry.job.former_mappers.remove(mapper)
            self._dirty.add(entry.job.id)

    def _tell_owners(self, job: Job, action: str, mappers: list[str] | None = None) -> None:
        """Tell the job's owners (and, for ``delete``, every mapper that held it) that it is over,
        in the background; an owner that is down hears of it when it comes back (a delete: by the
        housekeeping)."""
        targets = [(role, i) for role, i in job.owners.items() if role != "mapper"]
        targets += [("mapper", m) for m in (mappers if mappers is not None else self._mappers_of(job))]
        if action != "delete":
            targets = [(role, i) for role, i in targets if i == job.owners.get(role)]

        def tell(role: str, instance: str) -> None:
            try:
                hand_over(self.session, role, instance, Control(job.id, action), HAND_OVER_TIMEOUT)
            except NotHandedOver as e:
                log_event(log, logging.INFO, "an owner did not hear that a job is over", job=job.id, service=role,
                          instance=instance, action=action, error=str(e))
            except Exception as e:                          # a closed session: closing
                log_event(log, logging.DEBUG, "could not tell an owner", job=job.id, error=str(e))
        for role, instance in targets:
            try:
                self.owner_pool.submit(tell, role, instance)
            except RuntimeError:                            # the pool is shut down: closing
                return

    # -- creation -----------------------------------------------------------------------------
    def _reserve(self, entry: Entry) -> None:
        with self.lock:
            active = self.active_jobs()
            if active >= self.max_active_jobs:
                raise TooManyJobs(active, self.max_active_jobs)
            self._opening[entry.job.id] = entry

    def _unreserve(self, job_id: str) -> None:
        with self.lock:
            self._opening.pop(job_id, None)

    def _forget(self, job_id: str) -> None:
        """Remove a refused job's row (written before its source was asked)."""
        if self.store is None:
            return
        try:
            self.store.forget(job_id)
        except StoreUnavailable as e:       # it comes back failed after a restart: said so there
            log_event(log, logging.ERROR, "could not remove a refused job from the store", job=job_id,
                      error=str(e))

    def _add(self, entry: Entry) -> None:
        with self.lock:
            self.entries[entry.job.id] = entry
            self._opening.pop(entry.job.id, None)
            if entry.job.ended:
                entry.delivery = None
            pending, entry.pending = entry.pending, []
        self._save(entry.job)
        self._carry_out(entry, pending)

    def _pick_source(self) -> str | None:
        """A live source-service instance (round robin), waiting up to ``source_wait`` for one."""
        deadline = time.monotonic() + self.source_wait
        while True:
            ids = self._sources.ids("source")
            if ids:
                with self.lock:
                    self._next_source += 1
                    return ids[self._next_source % len(ids)]
            if self._closing.wait(0.05) or time.monotonic() >= deadline:
                return None

    def _fail_at_once(self, job: Job, error: str) -> None:
        job.state, job.error, job.finished = JobState.FAILED, error, time.time()

    def _open_source(self, entry: Entry) -> None:
        """Ask a source service to stream the job. Its refusals raise their errors; a missing
        or silent source service leaves the job failed with the reason."""
        job = entry.job
        instance = self._pick_source()
        if instance is None:
            return self._fail_at_once(job, NO_SOURCE)
        job.source_instance = entry.delivery.source_instance = instance
        for reply in self._ask_source(instance, self._source_request(entry)):
            if reply.ok is not None:
                self._apply_status(entry, SourceStatus.decode(payload_bytes(reply.ok)))
                return
            try:
                err = ErrorReply.decode(payload_bytes(reply.err))
            except (ProtoError, ValueError):
                continue
            error = source_error(err, job.source)
            if isinstance(error, RuntimeError):
                return self._fail_at_once(job, str(error))
            raise error
        self._fail_at_once(job, f"the source service {instance} did not answer")

    def _source_request(self, entry: Entry, seqs=None) -> SourceRequest:
        job = entry.job
        return SourceRequest(job.id, job.source, job.source_kind.value, job.mode, job.options,
                             window=job.options.get("window", self.window), stall_timeout=self.timing.stall_timeout,
                             seqs=None if seqs is None else np.asarray(sorted(seqs), np.int64), token=entry.token)

    def _ask_source(self, instance: str, request: SourceRequest) -> list:
        """The replies of one source instance; a get with no reply at all (its token up before
        its queryable) is asked again, up to ``source_timeout``."""
        deadline = time.monotonic() + self.source_timeout
        while True:
            replies = list(self.session.get(keys.source_open(instance), payload=request.encode(),
                                            timeout=max(0.1, deadline - time.monotonic())))
            if (replies or time.monotonic() >= deadline or instance not in self._sources.ids("source")
                    or self._closing.wait(0.1)):
                return replies

    # -- what the bus says ----------------------------------------------------------------------
    def _live_entry(self, job_id: str) -> Entry | None:
        entry = self.entries.get(job_id) or self._opening.get(job_id)
        return entry if entry is not None and entry.delivery is not None else None

    def _on_fused(self, sample) -> None:
        try:
            msg = job_message(FusedProgress, str(sample.key_expr), payload_bytes(sample))
        except (ProtoError, ValueError):
            return                          # the mapper counts malformed fused messages
        with self.lock:
            entry = self._live_entry(msg.job)
            if entry is None:
                return
            if msg.skipped is not None:
                if entry.delivery.skipped(msg.seq, msg.skipped, time.monotonic()):
                    self._sync(entry)
                return
            if not entry.delivery.fused(msg.seq, time.monotonic()):
                return
            job = entry.job
            for stage, sec in msg.timings.items():
                job.stage_seconds[stage] = job.stage_seconds.get(stage, 0.0) + sec
            for b in msg.late:
                job.late_branches[b] = job.late_branches.get(b, 0) + 1
            self._sync(entry)

    def _on_frame_error(self, sample) -> None:
        try:
            err = job_message(FrameError, str(sample.key_expr), payload_bytes(sample))
        except (ProtoError, ValueError):
            return
        with self.lock:
            entry = self._live_entry(err.job)
            if entry is None:
                return
            first = entry.delivery.frame_error is None
            if not entry.delivery.failed(err.seq, f"{err.stage}: {err.error}", time.monotonic()):
                return
            self._sync(entry)
        if first:
            log_event(log, logging.WARNING, "a frame of the job failed", job=err.job, seq=err.seq, stage=err.stage,
                      error=err.error)

    def _on_source_status(self, sample) -> None:
        try:
            status = job_message(SourceStatus, str(sample.key_expr), payload_bytes(sample))
        except (ProtoError, ValueError):
            return
        with self.lock:
            entry = self._live_entry(status.job)
        if entry is not None:
            self._apply_status(entry, status)

    def _on_bridge_control(self, sample) -> None:
        """A live job's end-of-stream from a bridge (the job's control key): passed on to the
        mapper when it carries the job's bridge token and a count that covers what was fused;
        refused, counted and logged otherwise."""
        key = str(sample.key_expr)
        try:
            msg = job_control(key, payload_bytes(sample))
        except (ProtoError, ValueError) as e:
            return self._refuse(key, "malformed", str(e))
        with self.lock:
            entry = self._live_entry(msg.job)
            if entry is None:
                return self._refuse(msg.job, "unknown", "no such job running")
            if not entry.delivery.live:
                return self._refuse(msg.job, "not-live", "the job streams from its source, whose end-of-stream is "
                                                         "the coordinator's own")
            if not hmac.compare_digest(msg.token.encode(), entry.token.encode()):
                return self._refuse(msg.job, "token", "it does not carry the job's bridge token")
            try:
                actions = entry.delivery.bridge_end(msg.frames or 0, time.monotonic())
            except dv.EndOfStreamRefused as e:
                return self._refuse(msg.job, "count", str(e))
            self._sync(entry)
        log_event(log, logging.INFO, "live job's end-of-stream", job=msg.job, frames=msg.frames)
        self._carry_out(entry, actions)

    def _refuse(self, job: str, reason: str, words: str) -> None:
        log_event(log, logging.WARNING, "end-of-stream refused", job=job, reason=reason, error=words)
        if self.metrics is not None:
            self.metrics.inc("controls_refused_total", reason=reason,
                             help="bridge controls refused: malformed, unknown job, not live, no or a wrong "
                                  "token, a count short of the frames fused")

    def _apply_status(self, entry: Entry, status: SourceStatus) -> None:
        """What a SourceStatus says of the job (from the instance streaming it only)."""
        job = entry.job
        if job.source_instance and status.instance and status.instance != job.source_instance:
            return
        with self.lock:
            if entry.delivery is None:
                return
            if status.ground_truth is not None:
                job.ground_truth = status.ground_truth
            actions = entry.delivery.source_status(status.state, status.frames_sent, status.frames_total,
                                                   status.error, time.monotonic())
            self._sync(entry)
        with self.lock:
            listed = job.id in self.entries
            if not listed:                  # still being opened: carried out once it is listed
                entry.pending.extend(actions)
        if listed:
            self._carry_out(entry, actions)

    def _sync(self, entry: Entry) -> None:
        """The job's record from its delivery's counters (called with the lock held)."""
        job, d = entry.job, entry.delivery
        job.frames_total, job.frames_sent = d.frames_total, d.frames_sent
        job.frames_fused, job.failed_seqs, job.frames_failed = len(d.fused_seqs), set(d.failed_seqs), len(d.failed_seqs)
        job.frames_skipped, job.frames_skipped_lag = len(d.skipped_seqs), d.skipped_lag
        job.frame_error, job.frames_integrated, job.frames_resent = d.frame_error, d.frames_integrated, d.frames_resent
        job.missing_seqs, job.missing_unknown, job.source_state = set(d.missing_seqs), d.missing_unknown, d.source_state
        if d.source_error and job.error is None and not job.ended:
            job.error = d.source_error
        self._dirty.add(job.id)

    # -- the ticker ----------------------------------------------------------------------------
    def _tick_loop(self) -> None:
        last_save = last_housekeeping = time.monotonic()
        while not self._closing.wait(TICK):
            now = time.monotonic()
            try:
                self._tick(now)
                if now - last_save >= SAVE_INTERVAL:
                    last_save = now
                    self._flush()
                if now - last_housekeeping >= HOUSEKEEPING:
                    last_housekeeping = now
                    if not self._housekeeping_busy.is_set():
                        self._housekeeping_busy.set()
                        self.housekeeper.submit(self._housekeeping)
            except Exception as e:          # one bad round must not stop the coordinator
                log_event(log, logging.ERROR, "coordinator round failed", error=str(e))

    def _tick(self, now: float) -> None:
        self._check_owners(now)
        alive = set(self._sources.ids("source"))
        with self.lock:
            entries = [e for e in self.entries.values() if e.delivery is not None]
            work = []
            for e in entries:
                d = e.delivery
                actions = d.sources(e.job.source_instance in alive, bool(alive), now) if not d.live else []
                work.append((e, actions + d.tick(now)))
                self._sync(e)
        for e, actions in work:
            self._carry_out(e, actions)

    def _carry_out(self, entry: Entry, actions: list) -> None:
        job = entry.job
        for a in actions:
            if isinstance(a, dv.End):
                self._end(entry, a.state, a.error)
            elif isinstance(a, dv.PublishEndOfStream):
                skip = np.asarray(a.skip, np.int64) if a.skip else None
                self._publish(keys.lifecycle(job.id), Control(job.id, "end-of-stream", frames=a.frames,
                                                              skip=skip).encode())
            elif isinstance(a, dv.PublishCancel):
                self._publish(keys.lifecycle(job.id), Control(job.id, "cancel").encode())
            elif isinstance(a, dv.QueryMap):
                self._in_flight(self.map_pool, entry, "map", self._query_map_for, entry)
            elif isinstance(a, dv.PollSource):
                self._in_flight(self.source_pool, entry, "poll", self._poll_source, entry)
            elif isinstance(a, dv.Resend):
                self._resend(entry, a)
            elif isinstance(a, dv.GiveUp):
                log_event(log, logging.WARNING, "frames given up on", job=job.id, seqs=compact_ranges(a.seqs),
                          rounds=a.rounds)
            elif isinstance(a, dv.TakeOver):
                log_event(log, logging.WARNING, "the source lost the job's stream: re-sending what the map lacks",
                          job=job.id, instance=job.source_instance, sent=a.sent, total=a.total)

    def _in_flight(self, pool: ThreadPoolExecutor, entry: Entry, kind: str, fn, *args) -> None:
        """Run ``fn`` on ``pool`` unless one of this kind is already in flight for the job."""
        with self.lock:
            if kind in entry.busy:
                return
            entry.busy.add(kind)

        def run():
            try:
                fn(*args)
            except Exception as e:          # a closed session, a bad reply: the next round asks again
                log_event(log, logging.WARNING, f"{kind} failed", job=entry.job.id, error=str(e))
            finally:
                with self.lock:
                    entry.busy.discard(kind)
        try:
            pool.submit(run)
        except RuntimeError:                # the pool is shut down: closing
            with self.lock:
                entry.busy.discard(kind)

    def _query_map_for(self, entry: Entry) -> None:
        payload, _ = query_map(self.session, entry.job.id, self.map_query_timeout)
        if payload is None:
            return
        snap = MapSnapshot.decode(payload)
        missing = None if snap.missing is None else snap.missing.tolist()
        with self.lock:
            if entry.delivery is None:
                return
            actions = entry.delivery.snapshot(snap.frames, snap.complete, missing, time.monotonic())
            self._sync(entry)
        self._carry_out(entry, actions)

    def _poll_source(self, entry: Entry) -> None:
        """Ask the source services for the job's status: a status is applied; when none comes
        and an instance answered that it has no stream of the job, the delivery hears so."""
        heard = unaware = False
        for reply in self.session.get(keys.source_status(entry.job.id), timeout=2.0):
            if reply.ok is not None:
                try:
                    self._apply_status(entry, SourceStatus.decode(payload_bytes(reply.ok)))
                    heard = True
                except (ProtoError, ValueError):
                    pass
                continue
            try:
                unaware |= ErrorReply.decode(payload_bytes(reply.err)).code == "not_found"
            except (ProtoError, ValueError):                # zenoh's own: a timeout
                pass
        if unaware and not heard:
            with self.lock:
                if entry.delivery is not None:
                    entry.delivery.source_unaware(time.monotonic())

    def _resend(self, entry: Entry, a: dv.Resend) -> None:
        job = entry.job
        alive = self._sources.ids("source")
        instance = job.source_instance if job.source_instance in alive else (alive[0] if alive else None)
        if not a.seqs or instance is None:
            log_event(log, logging.WARNING, "no source service to re-send frames from", job=job.id,
                      seqs=compact_ranges(a.seqs or a.unsent), round=a.round)
            return
        request = self._source_request(entry, a.seqs)
        log_event(log, logging.INFO, "frames re-sent", job=job.id, seqs=compact_ranges(a.seqs), round=a.round,
                  instance=instance)

        def ask() -> None:
            for reply in self.session.get(keys.source_open(instance), payload=request.encode(),
                                          timeout=min(self.source_timeout, 10.0)):
                if reply.ok is None:
                    try:
                        problem = ErrorReply.decode(payload_bytes(reply.err)).message
                    except (ProtoError, ValueError):      # zenoh's own (a timeout)
                        problem = payload_bytes(reply.err).decode("utf-8", "replace")
                    log_event(log, logging.WARNING, "the source did not take a re-send", job=job.id,
                              instance=instance, error=problem)
        self._in_flight(self.source_pool, entry, f"resend-{a.round}", ask)

    def _end(self, entry: Entry, state: JobState, error: str | None = None) -> None:
        job = entry.job
        with self.lock:
            if job.ended or self._closing.is_set():
                return
            if entry.delivery is not None:
                self._sync(entry)
            entry.delivery = None
            job.state, job.error, job.finished = state, error, time.time()
        self._save(job)
        self._tell_owners(job, "ended")
        log_event(log, logging.WARNING if state in (JobState.DEGRADED, JobState.FAILED) else logging.INFO,
                  "job ended", job=job.id, state=state.value, error=error)

    # -- persistence, retention, deletions ---------------------------------------------------------
    def _load(self) -> None:
        """The jobs of the store; one that had not ended comes back failed (the coordinator restarted)."""
        if self.store is None:
            return
        interrupted = []
        for record in self.store.load():
            try:
                job = job_from_record(record)
            except (KeyError, TypeError, ValueError) as e:
                log_event(log, logging.ERROR, "could not load job", job=record.get("id"), error=str(e))
                continue
            if not job.ended:
                self._fail_at_once(job, RESTARTED)
                interrupted.append(job)
            self.entries[job.id] = Entry(job)
        for job in interrupted:
            self._save(job)
            self._publish(keys.lifecycle(job.id), Control(job.id, "cancel").encode())
            self._tell_owners(job, "ended")
            log_event(log, logging.WARNING, "job failed: the coordinator restarted", job=job.id)

    def _save(self, job: Job, final: bool = False) -> None:
        if self.store is None or (self._closing.is_set() and not final):
            return
        with self.lock:
            entry = self.entries.get(job.id)
            if entry is None or entry.job is not job:
                return
            record = job_record(job)
            self._dirty.discard(job.id)
        try:
            self.store.put(record)
        except StoreUnavailable as e:       # written again by the next flush; said once until it works
            with self.lock:
                self._dirty.add(job.id)
                first, self._store_failing = not self._store_failing, True
            if first:
                log_event(log, logging.ERROR, "could not write a job to the store; trying again", job=job.id,
                          error=str(e))
            return
        if self._store_failing:
            self._store_failing = False
            log_event(log, logging.INFO, "the job store is written again", job=job.id)

    def _flush(self, final: bool = False) -> None:
        with self.lock:
            dirty = [self.entries[j].job for j in self._dirty if j in self.entries]
            self._dirty.clear()
        for job in dirty:
            self._save(job, final)

    def _housekeeping(self) -> None:
        try:
            self._retain()
            if self.store is not None:
                self._confirm_deletions()
        except Exception as e:              # a full disk must not stop the coordinator
            log_event(log, logging.ERROR, "could not keep the jobs", error=str(e))
        finally:
            self._housekeeping_busy.clear()

    def _retain(self) -> None:
        """Delete the ended jobs beyond the newest ``retain_jobs`` and those that ended more than
        ``retain_seconds`` ago (with their maps)."""
        if not self.retain_jobs and not self.retain_seconds:
            return
        ended = sorted((j for j in self.jobs() if j.ended), key=lambda j: (j.finished or j.created, j.created))
        doomed = {j.id: "more ended jobs than FUSEMAP_JOBS_RETAIN"
                  for j in (ended[:len(ended) - self.retain_jobs] if self.retain_jobs else [])}
        if self.retain_seconds:
            cutoff = time.time() - self.retain_seconds
            doomed.update({j.id: "ended more than FUSEMAP_JOBS_RETAIN_SECONDS ago" for j in ended
                           if (j.finished or j.created) < cutoff and j.id not in doomed})
        for job_id, why in doomed.items():
            try:
                self.delete(job_id)
            except (JobNotFound, JobConflict):
                continue
            log_event(log, logging.INFO, "job deleted by retention", job=job_id, reason=why)

    def _confirm_deletions(self) -> None:
        """Deleted jobs whose map a mapper may still hold: the delete handed again to each mapper
        that held it and is up, until each has confirmed (one from before jobs were partitioned:
        to every live mapper)."""
        live = self._owners["mapper"].ids("mapper")
        for job_id, mappers in self.store.pending_deletions():
            remaining = list(live if mappers is None else mappers)
            for m in [m for m in remaining if m in live]:
                try:
                    hand_over(self.session, "mapper", m, Control(job_id, "delete"), HAND_OVER_TIMEOUT)
                    remaining.remove(m)
                except NotHandedOver:
                    continue
            if mappers is None and live and not remaining:
                self.store.deletion_done(job_id)
            elif mappers is not None and remaining != mappers:
                self.store.deletion_done(job_id, remaining)

    # -- the bus -------------------------------------------------------------------------------
    def _publish(self, key: str, payload: bytes) -> None:
        publish(self.session, key, payload)

    def close(self) -> None:
        """Stop following the jobs (a job still running comes back failed when the coordinator
        starts again) and write every job. Closing again does nothing."""
        if self._closing.is_set():
            return
        self._closing.set()
        self._ticker.join(timeout=5)
        for s in self._subs:
            s.undeclare()
        self._sources.close()
        for tracker in self._owners.values():
            tracker.close()
        for pool in (self.map_pool, self.source_pool, self.housekeeper, self.owner_pool):
            pool.shutdown(wait=False, cancel_futures=True)
        self._flush(final=True)
        if self.store is not None:
            self.store.close()

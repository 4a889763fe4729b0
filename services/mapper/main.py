"""The mapper service: one global map per job, built from the fused detections of its frames.

    python -m services.mapper.main

Partitioned by job (:mod:`fusemap.runtime.ownership`): the coordinator hands each job to one
mapper instance on its owner key ``fusemap/owners/mapper/{instance}`` (a ``start`` Control naming
it; ``ended`` when the job is over; ``delete`` to drop its map), and the instance declares only
its jobs' keys: for each job it holds a map of, the queryable ``fusemap/jobs/{job}/map``, and while
the map is being built the subscribers ``fusemap/jobs/{job}/fused`` and
``fusemap/jobs/{job}/lifecycle`` (the coordinator's end-of-stream and cancel; a bridge's control
never reaches it). So the router brings a job's fused frames to its owner only, and only the
owner answers the job's map query. A job handed over from a lost instance (the start names it
as ``previous``) begins from that instance's saved map when its state folder is reachable
(``FUSEMAP_STATE_DIR`` with ``{instance}``, on a volume they share); the coordinator's re-sends
bring the rest. It answers ``fusemap/jobs/{job}/map`` with the current MapSnapshot (with the selector parameters
``provenance`` and ``trajectory``, also where each object came from and the camera poses:
``fusemap.runtime.wire.map_selector``); publishes MapUpdate on ``fusemap/jobs/{job}/map/updates``
(the changed objects with their provenance, and the frame's camera pose). Every job's map is
saved in one SQLite database under the instance's state folder (:class:`fusemap.mapping.store.MapStore`:
each save writes only the objects and frames that changed since the last) and loaded back at
start, so a restarted mapper has every map it had (saved at most once a save interval while
frames stream in, and at once at start and completion). Maps a mapper from before the database
left as JSON files in the folder are loaded once, moved into it and their files removed.

Completion goes by seqs, not counts (the delivery protocol: ``Control.skip`` and
``MapSnapshot.missing`` in ``proto/messages.py``): an
end-of-stream control announces the seqs ``0 .. frames-1`` less its ``skip`` (frames that will
never come); the map completes once every announced seq is integrated, or
``FUSEMAP_MAPPER_GRACE`` seconds after the last end-of-stream it received with the frames it has
(a live bridge has nobody to re-send). An end-of-stream received again (the coordinator
re-publishes it while it waits) replaces the expectation of an incomplete map and restarts the
grace clock; a complete map ignores it. The expectation is not saved: a restarted mapper learns
it from the next end-of-stream. The snapshot's ``missing`` is None before an end-of-stream;
then the announced seqs not integrated (frames received and waiting for an earlier one are not
missing), for a complete map those it completed without (saved with the map). A fused frame
whose seq is already integrated or waiting is ignored and counted (``duplicate_frames_total``).
A skipped frame's (``FusedDetections.skipped``: fusion's keyframe policy or a live job's lag
bound) is integrated in no way; its seq is not waited for and not missing, whether or not the
end-of-stream's ``skip`` names it (``frames_skipped_total{reason}``).

Fused frames are integrated in ``seq`` order (:class:`fusemap.mapping.in_order.InOrder`: a frame
waits up to 2 s, or while up to 16 others wait, for an earlier one that is neither integrated nor
skipped), so the map does not depend on the order they arrive in; once every announced seq has
arrived the waiting frames are integrated at once. A ``delete`` control drops a job's map and
its rows for good (the API has deleted the job); the job's later messages are ignored. Settings:
:class:`fusemap.runtime.settings.MapperServiceSettings`.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fusemap.mapping import MapperSettings, ObjectMap
from fusemap.mapping.in_order import InOrder
from fusemap.mapping.store import MapStore
from fusemap.perception.modes import selects_proposals
from fusemap.runtime.bus import publish
from fusemap.runtime.logs import log_event
from fusemap.runtime.ownership import JobKeys, serve_owner_key
from fusemap.runtime.seq_ranges import compact_ranges
from fusemap.runtime.service import Service, run_service
from fusemap.runtime.settings import MapperServiceSettings
from fusemap.runtime.wire import (
    cuboids_from_message, job_control, job_message, map_object_list, map_query_options, view_from_message,
)
from fusemap.types import CLASS_LIST
from proto import Control, ErrorReply, FusedDetections, MapSnapshot, MapUpdate, ProtoError, keys


class Expectation(NamedTuple):
    """What a job's last end-of-stream announced: the seqs to integrate, those never coming, when it came."""
    seqs: frozenset
    skip: frozenset
    since: float


class MapperService(Service):
    name = "mapper"
    settings_class = MapperServiceSettings
    ANSWERS_KEPT = 16                                      # jobs whose last encoded snapshots are kept

    def __init__(self, settings: MapperServiceSettings | None = None, **kw):
        super().__init__(settings, **kw)
        s = self.settings
        self.state_dir = s.state_folder(self.instance)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.grace = s.mapper_grace
        self.map_settings = MapperSettings(min_existence=s.mapper_min_existence, size_prior=s.mapper_size_prior)
        self.save_interval = s.mapper_save_interval
        self._dirty: dict[str, float] = {}                    # job -> when it first changed unsaved
        self.lock = threading.RLock()
        self.maps: dict[str, ObjectMap] = {}
        self.expected: dict[str, Expectation] = {}            # job -> its last end-of-stream (incomplete maps)
        self.deleted: set[str] = set()                        # jobs a delete control dropped: late messages ignored
        self._order: dict[str, InOrder] = {}                  # job -> fused frames waiting for an earlier one
        self.skipped: dict[str, set] = {}                     # job -> seqs fusion skipped (not mapped, not waited for)
        self.store: MapStore | None = None
        self._answers: dict[str, dict] = {}                  # job -> its last snapshots, encoded (_answer)
        self.job_keys = JobKeys()                              # the keys of the jobs this instance holds
        self._load()
        with self.lock:
            for job, m in self.maps.items():                   # its jobs as it left them: answered, and
                self._hold(job, streaming=not m.complete)      # an unfinished one resumed
        serve_owner_key(self, self._on_owner)
        self._failing: set[tuple[str, str]] = set()        # (loop, job) whose failure was logged
        self._timer = threading.Thread(target=self._watch_grace, daemon=True)
        self._timer.start()
        self.announce()

    # -- persistence -------------------------------------------------------------------------
    def _legacy_path(self, job: str) -> Path:
        """Where a mapper from before the database kept the job's map (a JSON file)."""
        return self.state_dir / f"{keys.check_id('job id', job)}.json"

    def _load(self) -> None:
        def damaged(aside, error):
            log_event(self.log, logging.ERROR, "map database damaged: set aside, starting an empty one",
                      file=str(aside), error=str(error))

        self._adopt_single_mappers_state()
        self.store = MapStore.open(self.state_dir / MapStore.FILE, on_damaged=damaged)
        maps, problems = self.store.load_all(self.map_settings)
        for p in problems:                # a damaged row must not stop the other maps loading
            log_event(self.log, logging.ERROR, "could not load map" if p.object_id is None else "could not load map object",
                      job=p.job, object=p.object_id, error=p.error)
        self.maps.update(maps)
        for p in sorted(self.state_dir.glob("*.json")):     # maps saved before the database: once, then moved in
            try:
                m = ObjectMap.load(p, self.map_settings)
                if m.job not in self.maps:                  # the database, written later, wins
                    self.store.save(m, full=True)
                    self.maps[m.job] = m
                p.unlink()
                log_event(self.log, logging.INFO, "map file moved into the database", file=str(p), job=m.job)
            except Exception as e:        # a damaged file must not stop the other maps loading
                log_event(self.log, logging.ERROR, "could not load map", file=str(p), error=str(e))
        self.metrics.set("maps", len(self.maps), help="maps held")

    def _adopt_single_mappers_state(self) -> None:
        """A mapper from before instances kept a folder each left its database in the folder they
        share (``FUSEMAP_STATE_DIR`` up to ``{instance}``): the first instance to start with none
        of its own moves it into its folder (a rename: one instance wins), so no saved map is lost."""
        shared = self.settings.shared_state_folder()
        old, new = (shared / MapStore.FILE if shared else None), self.state_dir / MapStore.FILE
        if old is None or not old.is_file() or new.exists() or old == new:
            return
        try:
            os.rename(old, new)
        except OSError:                                 # another instance took it first
            return
        for suffix in ("-wal", "-shm"):
            try:
                os.rename(str(old) + suffix, str(new) + suffix)
            except FileNotFoundError:
                pass
        log_event(self.log, logging.INFO, "the single mapper's database moved into this instance's folder",
                  file=str(old), to=str(new))

    def _save(self, m: ObjectMap, now: bool = True) -> None:
        """Persist a map (the objects and frames changed since its last save): at once
        (``now``: start, completion), or at most every ``FUSEMAP_MAPPER_SAVE_INTERVAL`` seconds
        while frames stream in."""
        if self.store is None:                               # closed
            return
        if now or time.monotonic() - self._dirty.setdefault(m.job, time.monotonic()) >= self.save_interval:
            t0 = time.perf_counter()
            rows = self.store.save(m)
            self.metrics.observe("save_seconds", time.perf_counter() - t0, help="seconds to save a map's changes")
            self.metrics.inc("saved_object_rows_total", rows, help="map object rows written or deleted")
            self._dirty.pop(m.job, None)

    def close(self) -> None:
        self.job_keys.close()
        super().close()
        with self.lock:
            if self.store is not None:
                for job in list(self._dirty):               # what changed since the last save
                    if job in self.maps:
                        self._save(self.maps[job])
                self.store.close()
                self.store = None

    # -- ownership ---------------------------------------------------------------------------
    def _hold(self, job: str, streaming: bool) -> None:
        """Declare the keys of a job this instance holds: its map queryable, and while the map is
        built (``streaming``) its fused and lifecycle subscribers. Held under the lock."""
        self.job_keys.declare(job, "map", lambda: self.session.declare_queryable(keys.map_(job), self._on_map_query))
        if streaming:
            self.job_keys.declare(job, "fused", lambda: self.session.declare_subscriber(keys.fused(job), self._on_fused))
            self.job_keys.declare(job, "lifecycle", lambda: self.session.declare_subscriber(keys.lifecycle(job),
                                                                                           self._on_control))
        self.metrics.set("jobs_owned", len(self.job_keys.jobs("fused")), help="jobs whose map this instance builds now")

    def _on_owner(self, msg: Control) -> int:
        """The coordinator's word on a job (its owner key): ``start`` takes it (its map begun, or
        taken from the lost owner's saved state), ``ended`` gives its streams up (the map stays,
        answered), ``delete`` drops it. Returns the frames the map holds."""
        with self.lock:
            if msg.action == "delete":
                self._delete(msg.job)
                return 0
            if msg.action == "ended":
                self.job_keys.release(msg.job, "fused", "lifecycle")
                self.skipped.pop(msg.job, None)
                self.metrics.set("jobs_owned", len(self.job_keys.jobs("fused")))
                m = self.maps.get(msg.job)
                return m.frames if m is not None else 0
            self.deleted.discard(msg.job)
            if msg.job not in self.maps and msg.previous:
                self._take_from(msg.job, msg.previous)
            m = self._map(msg.job)
            self._save(m)
            self._hold(msg.job, streaming=not m.complete)
            return m.frames

    def _take_from(self, job: str, previous: str) -> None:
        """Begin a job handed over from a lost instance with that instance's saved map, when its
        state folder is reachable; else (logged) from nothing, the coordinator's re-sends bringing
        every frame."""
        folder = self.settings.peer_state_folder(previous)
        path = folder / MapStore.FILE if folder is not None else None
        if path is None or not path.exists():
            log_event(self.log, logging.WARNING, "job taken over without the lost owner's map (its state is not "
                      "reachable here): every frame comes again", job=job, previous=previous,
                      state=str(path) if path else "")
            return
        peer = MapStore(path)
        try:
            m, problems = peer.load(job, self.map_settings)
        finally:
            peer.close()
        for p in problems:
            log_event(self.log, logging.ERROR, "could not load the lost owner's map", job=job, previous=previous,
                      object=p.object_id, error=p.error)
        if m is None:
            log_event(self.log, logging.WARNING, "the lost owner had saved no map of the job", job=job,
                      previous=previous)
            return
        self.store.save(m, full=True)
        self.maps[job] = m
        self.metrics.set("maps", len(self.maps))
        self.metrics.inc("maps_taken_over_total", help="maps begun from a lost owner's saved state")
        log_event(self.log, logging.INFO, "job taken over with the lost owner's map", job=job, previous=previous,
                  frames=m.frames, objects=len(m.objects))

    # -- handlers ----------------------------------------------------------------------------
    def _map(self, job: str) -> ObjectMap:
        if job not in self.maps:
            self.maps[job] = ObjectMap(job, CLASS_LIST, self.map_settings)
            self.metrics.set("maps", len(self.maps))
        return self.maps[job]

    def _on_fused(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            msg = job_message(FusedDetections, key, sample.payload.to_bytes())
            detections = cuboids_from_message(msg)         # its class list and provenance, as the map's types
        except (ProtoError, ValueError) as e:
            self.bad_message(key, e)
            return
        with self.lock:
            if msg.job in self.deleted or msg.job not in self.maps:
                return                                       # not (or no longer) this instance's job
            m = self.maps[msg.job]
            waiting = self._order.get(msg.job)
            if msg.seq in m.seqs or (waiting is not None and msg.seq in waiting.pending):
                self.metrics.inc("duplicate_frames_total")   # a seq integrated or waiting: ignored
                return
            if m.complete:
                self.metrics.inc("late_frames_total", help="fused frames of a complete map: ignored")
                return
            if msg.skipped is not None:                      # nothing to map: the frames after it need not wait
                self.skipped.setdefault(msg.job, set()).add(msg.seq)
                self.metrics.inc("frames_skipped_total", help="skipped frames fusion announced (not mapped)",
                                 reason=msg.skipped)
                self._integrate(m, self._order_of(m).due(time.monotonic()))
            else:
                self._integrate(m, self._order_of(m).push(msg.seq, (msg, detections), time.monotonic()))
            self._maybe_finish(msg.job)

    def _order_of(self, m: ObjectMap) -> InOrder:
        """The job's frames waiting for an earlier one; none waits for a seq the map has or the
        end-of-stream skips."""
        order = self._order.get(m.job)
        if order is None:
            job = m.job

            def done(seq: int) -> bool:
                exp = self.expected.get(job)
                return seq in m.seqs or seq in self.skipped.get(job, ()) or (exp is not None and seq in exp.skip)

            order = self._order[job] = InOrder(done=done)
        return order

    def _integrate(self, m: ObjectMap, due: list) -> None:
        """Integrate fused frames (as :class:`InOrder` releases them: each a fused message and its
        detections), publish and save."""
        for _, (msg, detections) in due:
            t0 = time.perf_counter()
            try:
                change = m.integrate(msg.seq, detections, pose=msg.T_map_cam,
                                     view=view_from_message(msg),
                                     selected=selects_proposals(msg.mode) and "detector2d" not in msg.late)
            except ValueError as e:      # e.g. probabilities over another class list
                self.bad_message(keys.fused(msg.job), e)
                continue
            self.metrics.inc("frames_integrated_total", help="fused frames integrated into maps")
            self.metrics.observe("frame_stage_seconds", time.perf_counter() - t0, stage="integrate")
            self._save(m, now=False)
            self._publish(m, msg.seq, change.changed + change.new, change.removed)

    def _on_control(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            msg = job_control(key, sample.payload.to_bytes())
        except (ProtoError, ValueError) as e:
            self.bad_message(key, e)
            return
        with self.lock:
            if msg.job in self.deleted or msg.job not in self.maps:
                return
            if msg.action == "end-of-stream":
                self._expect(msg)
            elif msg.action == "cancel":
                self.expected.pop(msg.job, None)

    def _expect(self, msg: Control) -> None:
        """An end-of-stream: the seqs the map must integrate, replacing what an earlier one
        announced and restarting the grace clock; a complete map ignores it."""
        m = self._map(msg.job)
        if m.complete:
            return
        skip = frozenset(int(q) for q in msg.skip) if msg.skip is not None else frozenset()
        seqs = frozenset(range(msg.frames or 0)) - skip
        again = msg.job in self.expected
        self.expected[msg.job] = Expectation(seqs, skip, time.monotonic())
        log_event(self.log, logging.INFO, "end of stream again" if again else "end of stream", job=msg.job,
                  frames=msg.frames or 0, skip=len(skip), missing=len(seqs - m.seqs))
        self._maybe_finish(msg.job)

    def _delete(self, job: str) -> None:
        """Drop a job's map and its rows for good (a delete control; the API has forgotten the job)."""
        self.deleted.add(job)
        self.job_keys.release(job)
        self._answers.pop(job, None)
        self.maps.pop(job, None)
        self.expected.pop(job, None)
        self._order.pop(job, None)
        self.skipped.pop(job, None)
        self._dirty.pop(job, None)
        self.store.delete(job)
        self._legacy_path(job).unlink(missing_ok=True)
        self.metrics.set("maps", len(self.maps))
        self.metrics.set("jobs_owned", len(self.job_keys.jobs("fused")))
        log_event(self.log, logging.INFO, "map deleted", job=job)

    def _maybe_finish(self, job: str, force: bool = False) -> None:
        """Complete the job's map when every seq its end-of-stream announced is integrated (the
        frames waiting in order are integrated as soon as the rest has come), or, ``force``d
        (the grace time is over), with what it has."""
        exp = self.expected.get(job)
        if exp is None:
            return
        m = self._map(job)
        if m.complete:
            del self.expected[job]
            return
        skipped = self.skipped.get(job, ())
        missing = exp.seqs.difference(m.seqs, skipped)
        order = self._order.get(job)
        if order is not None and len(order) and (force or missing.issubset(order.pending)):
            self._integrate(m, order.flush())               # all announced frames are here: no more to wait for
            missing = exp.seqs.difference(m.seqs, skipped)
        if missing and not force:
            return
        self._order.pop(job, None)
        self.skipped.pop(job, None)
        removed = m.finish(missing)
        del self.expected[job]
        self._save(m)
        self._publish(m, max(m.seqs, default=0), m.snapshot().ids.tolist(), removed)
        self.metrics.inc("jobs_completed_total", help="maps finished at end of stream")
        if missing:
            self.metrics.inc("jobs_completed_missing_total", help="maps the grace time finished without some announced frames")
            log_event(self.log, logging.WARNING, "map complete without some announced frames", job=job,
                      objects=len(m.objects), frames=m.frames, missing=len(missing), seqs=compact_ranges(m.missing))
        else:
            log_event(self.log, logging.INFO, "map complete", job=job, objects=len(m.objects), frames=m.frames)

    def _missing(self, m: ObjectMap) -> list[int] | None:
        """The snapshot's ``missing``: None before an end-of-stream; then the announced seqs not
        integrated and not waiting in order; for a complete map, those it completed without."""
        if m.complete:
            return m.missing
        exp = self.expected.get(m.job)
        if exp is None:
            return None
        order = self._order.get(m.job)
        return sorted(exp.seqs.difference(m.seqs, order.pending if order is not None else (),
                                          self.skipped.get(m.job, ())))

    def _watch_grace(self) -> None:
        """Every 0.5 s, for every job: save a changed map, release frames held too long for an
        earlier one, complete a map past its grace time. One job's failure is logged and counted
        (``loop_errors_total``) and the loop goes on with the others."""
        while not self.stopped.wait(0.5):
            with self.lock:
                for job in list(self._dirty):                 # flush maps that changed since their last save
                    if job in self.maps and time.monotonic() - self._dirty[job] >= self.save_interval:
                        self._guarded("save", job, self._save, self.maps[job])
                for job, order in list(self._order.items()):  # frames held too long for an earlier one
                    if job in self.maps and not self.maps[job].complete:
                        self._guarded("release", job, self._release_due, job, order)
                for job, exp in list(self.expected.items()):
                    if time.monotonic() - exp.since > self.grace:
                        self._guarded("grace", job, self._maybe_finish, job, True)

    def _release_due(self, job: str, order) -> None:
        due = order.due(time.monotonic())
        if due:
            self._integrate(self.maps[job], due)
            self._maybe_finish(job)

    def _guarded(self, loop: str, job: str, step, *args) -> None:
        """One job's step of the background loop; a failure is the job's, not the loop's."""
        try:
            step(*args)
        except Exception as e:                             # noqa: BLE001 (any failure: the loop goes on)
            self.metrics.inc("loop_errors_total", loop=loop)
            if (loop, job) not in self._failing:            # logged once a job and loop, counted each time
                self._failing.add((loop, job))
                log_event(self.log, logging.ERROR, "a job's step of the mapper's loop failed", loop=loop, job=job,
                          error=f"{type(e).__name__}: {e}")

    def _publish(self, m: ObjectMap, seq: int, ids, removed) -> None:
        changed = map_object_list(m.snapshot(ids), m.provenance(ids))
        publish(self.session, keys.map_updates(m.job),
                MapUpdate(m.job, seq, changed, sorted(removed), T_map_cam=m.pose(seq)).encode())

    def _on_map_query(self, query) -> None:
        key = str(query.key_expr)
        try:
            job = keys.parse_job(key)
        except ValueError as e:
            query.reply_err(ErrorReply(str(e), "key").encode())
            return
        with self.lock:
            m = self.maps.get(job)
            if m is None:
                self._answers.pop(job, None)
                query.reply_err(ErrorReply(f"no map for job {job!r}", "job", "not_found").encode())
                return
            payload = self._answer(m, frozenset(map_query_options(query.parameters)))
        query.reply(query.key_expr, payload)

    def _answer(self, m: ObjectMap, options: frozenset) -> bytes:
        """The encoded MapSnapshot of ``m`` with ``options``, kept while the map is unchanged: a
        map changes only by integrating a new frame (``frames`` grows) or finishing (``complete``),
        and its ``missing`` by an end-of-stream or a frame arriving, so the same map object, frame
        count, completeness and missing seqs give the same snapshot. Held under the lock."""
        missing = self._missing(m)
        state = (m, m.frames, m.complete, None if missing is None else tuple(missing))
        kept = self._answers.pop(m.job, None)
        if kept is None or kept["state"] != state:          # changed (or another map object): start over
            kept = {"state": state}
        self._answers[m.job] = kept                        # the most recently asked last
        while len(self._answers) > self.ANSWERS_KEPT:
            del self._answers[next(iter(self._answers))]
        if options not in kept:
            snap = MapSnapshot(m.job, map_object_list(m.snapshot(), m.provenance() if "provenance" in options else None),
                               m.frames, m.complete, missing=None if missing is None else np.array(missing, np.int64))
            if "trajectory" in options:
                snap.trajectory_seqs, snap.trajectory = m.trajectory()
            kept[options] = snap.encode()
        return kept[options]

def main() -> None:
    run_service(MapperService)


if __name__ == "__main__":
    main()

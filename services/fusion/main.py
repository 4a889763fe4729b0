"""The fusion service: joins each frame with its branches' results and fuses them.

    python -m services.fusion.main

Partitioned by job (:mod:`fusemap.runtime.ownership`): the coordinator hands each job to one
fusion instance on its owner key ``fusemap/owners/fusion/{instance}`` (a ``start`` Control naming
it, with the job's pipeline mode, fusion settings and the SHA-256 of its token), and the instance
subscribes that job's ``fusemap/jobs/{job}/frames`` only, until the coordinator says the job
``ended`` (or ``delete``); so the router brings a job's frames to its owner alone. For each frame it sends the frame to one live
worker of each branch its mode needs (load-balanced, re-sent on timeout or a lost worker: see
``fusemap.runtime.dispatch.Dispatcher``), waits for both up to the branch deadline (settings:
:class:`fusemap.runtime.settings.FusionServiceSettings`), fuses what it has (a late branch is recorded in the message's ``late``) and publishes
FusedDetections on ``fusemap/jobs/{job}/fused``. A frame it cannot fuse (any error on the way)
is logged, counted (``frame_errors_total``) and reported as a FrameError (stage ``fusion``, the
error's text) on ``fusemap/jobs/{job}/errors``, so the job's runner knows that seq will not come.

Frames are keyed by (job, seq). A frame that arrives again (a re-send after a mapper or router
restart lost its fused message): while it is being fused it is skipped (its result will come;
``duplicate_frames_total``); once fused, its encoded FusedDetections is published again from a
replay cache (``frames_replayed_total``; the newest fused messages, at most
:attr:`FusionService.REPLAY_BYTES` bytes, the oldest evicted); a frame that failed, or whose
message was evicted, is fused again. So a re-sent frame always yields a fused message or a
FrameError.

A frame must carry its job's token: the job's start gives the token's SHA-256, and a frame whose
token does not hash to it is dropped (``frames_refused_total``, logged once per job), so a peer that may put frames
cannot put them into another's job.

Not every frame is fused. The job's keyframe policy (``options.fusion.keyframe_*``,
:mod:`fusemap.perception.keyframes`; off for recorded jobs by default, on for live ones) skips a
frame whose camera has not moved or turned enough since the last frame fused; and a live job's
``max_lag`` skips a frame that waited longer than that for its turn (fusion cannot keep up with
the camera), so the map never falls behind it without bound. A skipped frame's fused message
carries no detections and ``skipped`` (``keyframe`` or ``lag``): the job counts it
(``frames.skipped``), the source's window moves on, the mapper integrates nothing of it and does
not wait for it (``frames_skipped_total{reason}``).

Algorithm 1 reuses the depth segmentation the 3D branch's reply carries (rebuilt on the frame);
only when that reply is late, failed or carries none does the fusion segment the frame itself.

"""

from __future__ import annotations

import hashlib
import hmac
import logging
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor, wait

from fusemap.perception.fusion import BRANCHES, VIEW_STEP, FusionSettings, fuse_frame
from fusemap.perception.keyframes import KeyframeGate
from fusemap.runtime.bus import publish
from fusemap.runtime.dispatch import DispatchError, Dispatcher
from fusemap.runtime.logs import log_event
from fusemap.runtime.ownership import JobKeys, serve_owner_key
from fusemap.runtime.service import Service, run_service
from fusemap.runtime.settings import FusionServiceSettings
from fusemap.ops.geometry import GeometryError
from fusemap.runtime.wire import (
    cuboids_from_message, frame_from_message, fused_message, instances_from_message, job_message, skipped_message,
)
from fusemap.runtime.wire_segmentation import segmentation_from_message
from proto import Control, Detections2D, Detections3D, FrameError, FrameMessage, ProtoError, keys


class FusionService(Service):
    name = "fusion"
    settings_class = FusionServiceSettings
    REPLAY_BYTES = 64 * 2**20          # the replay cache's bound: bytes of encoded fused messages kept

    def __init__(self, settings: FusionServiceSettings | None = None, **kw):
        super().__init__(settings, **kw)
        s = self.settings
        self.deadline = s.branch_deadline
        self.dispatch = {kind: Dispatcher(self.session, kind, timeout=s.worker_timeout, max_in_flight=s.worker_inflight)
                         for kind in keys.WORKER_KINDS}
        self.pool = ThreadPoolExecutor(s.fusion_threads, thread_name_prefix="fuse")
        self.lock = threading.Lock()
        self.job_settings: dict[str, FusionSettings] = {}     # the jobs this instance owns: their settings
        self.gates: dict[str, KeyframeGate] = {}              # each owned job's keyframe policy (its last keyframe)
        self.frame_keys: dict[str, str] = {}                   # job -> SHA-256 (hex) of the token its frames carry
        self.refusals_logged: set[str] = set()                 # owned jobs whose refused frame was logged
        self.stopping = threading.Event()                       # close() has begun: no frame is failed now
        self.fusing: set[tuple[str, int]] = set()               # (job, seq) of the frames being fused now
        self.replay: OrderedDict[tuple[str, int], bytes] = OrderedDict()   # (job, seq) -> its fused message, oldest first
        self.replay_bytes = 0
        self.job_keys = JobKeys()                               # each owned job's frames subscriber
        serve_owner_key(self, self._on_owner)
        self.announce()

    def _on_owner(self, msg: Control) -> int:
        """The coordinator's word on a job (its owner key): ``start`` takes it (its settings and
        token kept, its frames subscribed), ``ended`` and ``delete`` give it up (its frames key
        undeclared, what was kept of it dropped)."""
        job = msg.job
        if msg.action == "start":
            settings = FusionSettings.from_options(msg.options)
            with self.lock:
                self.job_settings[job] = settings
                self.gates.setdefault(job, settings.keyframe_gate())
                if msg.token_sha256:
                    self.frame_keys[job] = msg.token_sha256
            self.job_keys.declare(job, "frames", lambda: self.session.declare_subscriber(keys.frames(job),
                                                                                        self._on_frame))
            log_event(self.log, logging.INFO, "job taken", job=job, mode=settings.mode)
        else:
            self.job_keys.release(job)
            with self.lock:
                self.job_settings.pop(job, None)
                self.gates.pop(job, None)
                self.frame_keys.pop(job, None)
                self.refusals_logged.discard(job)
                for ident in [i for i in self.replay if i[0] == job]:
                    self.replay_bytes -= len(self.replay.pop(ident))
        return 0

    def _on_frame(self, sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        try:
            frame = job_message(FrameMessage, key, payload)
        except (ProtoError, ValueError) as e:
            self.bad_message(key, e)
            return
        with self.lock:
            settings = self.job_settings.get(frame.job)
        if settings is None:        # the job was given up a moment ago (its subscriber is going)
            self.metrics.inc("frames_unowned_total", help="frames of a job this instance no longer owns: dropped")
            return
        self._admit(frame, payload, settings)

    def _admit(self, frame: FrameMessage, payload: bytes, settings: FusionSettings) -> None:
        """A frame of an owned job: refused without its job's token; skipped while the same frame
        is being fused; answered from the replay cache once fused (or skipped); skipped when the
        job's keyframe policy finds nothing new in it; else fused on the pool. Only an authentic
        frame counts as the job's (job, seq), so another's frame never holds up the job's own."""
        if not self._authentic(frame):
            return
        ident = (frame.job, frame.seq)
        with self.lock:
            if ident in self.fusing:
                self.metrics.inc("duplicate_frames_total")
                return
            fused = self.replay.get(ident)
            if fused is None:
                self.fusing.add(ident)
                gate = self.gates.get(frame.job)
                keyframe = gate is None or gate.admit(frame.T_map_cam, frame.stamp)
        if fused is not None:
            publish(self.session, keys.fused(frame.job), fused)
            self.metrics.inc("frames_replayed_total", help="frames received again whose fused message was published again")
            return
        self.metrics.inc("frames_received_total", help="frames received")
        if not keyframe:
            self._skip(frame, settings, "keyframe", {})
            return
        self.pool.submit(self._process, frame, payload, settings, time.monotonic())

    def _skip(self, message: FrameMessage, settings: FusionSettings, reason: str, timings: dict) -> None:
        """Publish the frame's skipped message (kept for a replay, so a re-send is skipped
        again): the job counts it, the source's window moves on, the mapper does not wait for it."""
        skipped = skipped_message(message.job, message.seq, message.stamp, settings.mode, reason, timings).encode()
        with self.lock:
            self._keep((message.job, message.seq), skipped)
        publish(self.session, keys.fused(message.job), skipped)
        self.metrics.inc("frames_skipped_total", help="frames not mapped: no keyframe, or waited past the job's "
                                                      "max_lag", reason=reason)

    def _authentic(self, frame: FrameMessage) -> bool:
        """Whether the frame carries its job's token (its SHA-256 is the one the job's start, or
        the coordinator, gave; a job that has none, a start from a test harness, takes any). A
        frame without it is dropped, counted (``frames_refused_total``)
        and logged once per job; no FrameError, which would count the job's own frame of that seq
        as failed."""
        with self.lock:
            key = self.frame_keys.get(frame.job)
        if key is None or hmac.compare_digest(hashlib.sha256(frame.token.encode()).hexdigest(), key):
            return True
        self.metrics.inc("frames_refused_total", help="frames that did not carry their job's token, dropped")
        with self.lock:
            first = frame.job not in self.refusals_logged
            self.refusals_logged.add(frame.job)
        if first:
            log_event(self.log, logging.WARNING, "frame refused: it does not carry its job's token (later ones of "
                                                 "the job are only counted)", job=frame.job, seq=frame.seq)
        return False

    def _keep(self, ident: tuple[str, int], fused: bytes | None) -> None:
        """The frame is fused (``fused``: its encoded message, kept for a replay) or failed
        (None): it is no longer being fused. Held under the lock; the oldest kept messages go
        past :attr:`REPLAY_BYTES`."""
        self.fusing.discard(ident)
        if fused is None:
            return
        old = self.replay.pop(ident, None)
        self.replay_bytes -= len(old) if old is not None else 0
        self.replay[ident] = fused
        self.replay_bytes += len(fused)
        while self.replay_bytes > self.REPLAY_BYTES and self.replay:
            self.replay_bytes -= len(self.replay.popitem(last=False)[1])

    def _process(self, message: FrameMessage, payload: bytes, settings: FusionSettings, received: float) -> None:
        """Fuse one frame and publish its FusedDetections (kept for a replay), or, when anything
        on the way fails, its FrameError. A frame that waited for its turn longer than the job's
        ``max_lag`` since it was ``received`` (monotonic seconds) is skipped instead."""
        waited = time.monotonic() - received
        if settings.max_lag and waited > settings.max_lag:
            self._skip(message, settings, "lag", {"wait": waited})
            return
        t0 = time.perf_counter()
        ident = (message.job, message.seq)
        try:
            instances, proposals, det3, late, timings = self._branches(message, payload, settings)
            timings["wait"] = time.perf_counter() - t0
            fused = self._fuse(message, settings, instances, proposals, late, timings, det3)
        except Exception as e:  # one bad frame never stops the service
            with self.lock:
                self._keep(ident, None)
            self._failed(message, e)
            return
        with self.lock:
            self._keep(ident, fused)                     # kept before it is out: a re-send replays it
        publish(self.session, keys.fused(message.job), fused)
        self.metrics.inc("frames_fused_total", help="frames fused and published")
        self.metrics.observe_stages({**timings, "total": time.perf_counter() - t0})

    def _failed(self, message: FrameMessage, error: Exception) -> None:
        """A frame that could not be fused: logged, counted, and a FrameError on the job's errors key.
        A frame left unfused because this fusion is stopping is no failure of the frame: it is
        only logged (its job's delivery brings it again, to the fusion that comes next)."""
        text = str(error) or type(error).__name__
        if self.stopping.is_set():
            log_event(self.log, logging.INFO, "frame left unfused: the service is stopping", job=message.job,
                      seq=message.seq)
            return
        self.metrics.inc("frame_errors_total", help="frames that could not be fused")
        log_event(self.log, logging.ERROR, "could not fuse frame", job=message.job, seq=message.seq, error=text)
        try:
            publish(self.session, keys.frame_errors(message.job),
                    FrameError(message.job, message.seq, "fusion", f"{type(error).__name__}: {text}").encode())
        except Exception as e:          # a closed session: the service is stopping
            log_event(self.log, logging.WARNING, "could not publish a frame error", job=message.job, seq=message.seq,
                      error=str(e))

    def _branches(self, message: FrameMessage, payload: bytes, settings: FusionSettings):
        """Send the frame to one worker of each branch its mode needs and wait for the replies up
        to the deadline: (instances or None, proposals or None, the 3D reply or None, late branches,
        branch timings)."""
        futures = {k: self.dispatch[k].submit(payload) for k in BRANCHES[settings.mode]}
        wait(list(futures.values()), timeout=self.deadline)
        instances = proposals = det3 = None
        late, timings = [], {}
        for kind, fut in futures.items():
            reply = self._reply(message, kind, fut)
            if reply is None:
                late.append(kind)
            elif kind == "detector2d":
                det2 = Detections2D.decode(reply)
                instances = instances_from_message(det2)
                timings["detector2d"] = det2.seconds
            else:
                det3 = Detections3D.decode(reply)
                proposals = cuboids_from_message(det3)
                timings["detector3d"] = det3.seconds
        return instances, proposals, det3, late, timings

    def _reply(self, message: FrameMessage, kind: str, fut) -> bytes | None:
        """A branch's reply payload, or None (counted) when it missed the deadline or failed."""
        if not fut.done():
            self.metrics.inc("late_branches_total", help="branch results that missed the deadline", branch=kind)
            return None
        try:
            return fut.result()
        except DispatchError as e:
            self.metrics.inc("branch_errors_total", help="branch requests that failed", branch=kind)
            log_event(self.log, logging.WARNING, "branch failed", job=message.job, seq=message.seq, branch=kind,
                      error=str(e))
            return None

    def _segmentation(self, message: FrameMessage, frame, det3: Detections3D | None, instances):
        """The frame's depth segmentation rebuilt from the 3D branch's reply (it segmented the
        frame already): None, so that fuse_frame segments the frame itself, when the reply is late,
        absent or has none, or when Algorithm 1 has nothing to rectify. Labels that do not fit the
        frame are logged and counted, and the frame is segmented here."""
        if det3 is None or instances is None or not len(instances):
            return None, None
        t0 = time.perf_counter()
        try:
            seg = segmentation_from_message(det3, frame)
        except GeometryError as e:
            self.metrics.inc("bad_segmentations_total", help="3D replies whose segmentation did not fit the frame")
            log_event(self.log, logging.WARNING, "3D branch's segmentation does not fit the frame", job=message.job,
                      seq=message.seq, error=str(e))
            return None, None
        return seg, (None if seg is None else time.perf_counter() - t0)

    def _fuse(self, message: FrameMessage, settings: FusionSettings, instances, proposals,
              late: list[str], timings: dict, det3: Detections3D | None = None) -> bytes:
        """Fuse a frame's branch results: the encoded FusedDetections for the job's fused key."""
        frame = frame_from_message(message)
        seg, rebuilt = self._segmentation(message, frame, det3, instances)
        fused, steps = fuse_frame(frame.depth, frame.K, frame.T_map_cam, settings, instances, proposals,
                                  segmentation=seg)
        if rebuilt is not None:
            steps["depthseg"] = rebuilt                 # rebuilding the 3D branch's segmentation
        timings.update(steps)
        msg = fused_message(message.job, frame.seq, frame.stamp, settings.mode, fused, late, timings,
                            pose=frame.T_map_cam, view=frame.view(VIEW_STEP))
        return msg.encode()

    def update_metrics(self) -> None:
        """The dispatchers' queue depths: requests waiting for a worker, and sent ones unanswered."""
        for kind, d in self.dispatch.items():
            self.metrics.set("dispatch_pending", d.pending(), kind=kind)
            self.metrics.set("dispatch_in_flight", sum(d.in_flight().values()), kind=kind)
        with self.lock:
            self.metrics.set("replay_bytes", self.replay_bytes, help="bytes of fused messages kept for a replay")
            self.metrics.set("jobs_owned", len(self.job_settings), help="jobs this instance fuses now")

    def close(self) -> None:
        self.stopping.set()
        self.job_keys.close()
        for d in self.dispatch.values():
            d.close()
        self.pool.shutdown(wait=False, cancel_futures=True)
        super().close()


def main() -> None:
    run_service(FusionService)


if __name__ == "__main__":
    main()

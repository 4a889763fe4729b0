"""The source service: a job's frames from a synthetic scene or a recorded sequence.

    python -m services.source.main

The job coordinator asks one instance, on ``fusemap/source/{instance}/open``, with a
:class:`proto.SourceRequest`: a scene name (``office:2``, rendered once into the data root's
``cache/synthetic/`` folder) or a sequence path under the data root (any layout
``fusemap.sequence.open_sequence`` reads). The request is checked at once, before anything is
rendered or read beyond a sequence's list files, and answered with a :class:`proto.SourceStatus`
(``opening``), or with an :class:`proto.ErrorReply` whose ``code`` says why: ``refused`` (a
path outside the data root, also through a symbolic link: the sequence folder, any of its
folders or any file it names must resolve inside the data root), ``not_found`` (no such
sequence), ``bad_sequence`` (not a readable sequence), ``bad_request`` (a bad scene name or
option, or a job too large: see below). Messages name the source and its files as the client
gave them, relative to the data root, never by the server's absolute paths.

Resource cap: a job's frames x width x height may not exceed ``FUSEMAP_SOURCE_MAX_JOB_PIXELS``
(:attr:`~fusemap.runtime.settings.SourceServiceSettings.source_max_job_pixels`, default
614 400 000: 2000 frames of 640x480). A larger scene is refused naming ``options.frames`` (or
``options.size`` when only the size was given; ``source`` when neither), a larger sequence
naming ``source``; the message states the cap and the variable.

Poses and gravity (``docs/architecture.md`` "Poses", "Gravity"): a synthetic scene's reported
poses drift with ``pose_noise: "odometry"``; ``poses: "odometry"`` replaces them by RGB-D
odometry's (from the identity where the recording has none: a TUM folder without
groundtruth.txt or a bag without a pose topic or tf is opened without poses only for such a job,
and refused as ``bad_sequence`` otherwise); then ``gravity`` (``planes``, ``imu``, ``auto``)
turns the map frame so that z is up, "up" estimated once per job (from 60 frames spread over
the sequence; with odometry, its first 60) before the first frame is sent, and kept, so that a
re-send gives each frame the pose it had. ``imu`` is refused at once, naming
``options.gravity``, unless the sequence has TUM's ``accelerometer.txt`` (checked inside the
data root like its other files); a sequence whose depth gives no estimate fails the job with an
error naming ``options.gravity``.

Then, on a thread of its own, the job's stream: the synthetic scene is rendered if it is not
cached, then the frames (uint16-millimetre depth) are published on ``fusemap/jobs/{job}/frames``
with back-pressure (at most ``window`` frames sent and not yet seen on
``fusemap/jobs/{job}/fused``), then the status ``ended`` with the number of frames sent. The
source publishes no control: the coordinator publishes the job's start and its end-of-stream
(from this status) on the job's lifecycle key, the only one fusion and the mapper obey. Frames carry ``seq`` 0..N-1, their
position in the sequence (a recording's own numbers may have gaps; the delivery contract
expects 0..N-1). The stream fails when no frame is fused for ``stall_timeout`` seconds while
the window is full; a cancel control on the job's lifecycle key stops it, also while the scene is being
rendered (the renderer is asked before each frame, so a cancel takes about one frame's render
time; a cancelled or failed rendering leaves no ``sequence.json``, so it is never taken for a
complete cache and the next job renders it again). Every change (opened, each frame sent,
ended, failed, cancelled) is published as a SourceStatus on ``fusemap/jobs/{job}/source``,
which this service also answers as a queryable.

Re-send (the delivery protocol, ``docs/architecture.md``): a SourceRequest with ``seqs`` asks
for those frames of the job again, from the same source (the synthetic cache or the
sequence). They are published with back-pressure (counting the fused messages of those seqs),
and the job's stream keeps its state and
``frames_sent``, and its SourceStatus answers the query and is published again once the
re-send is done. Any instance may be asked: one that never streamed the job (say, after a
restart) opens the source then, checking it as for a new job, and reports the job ``ended``
with all its frames sent (a re-send is only asked of a job whose stream ended). Seqs outside
the source's 0..N-1 are refused with an ErrorReply naming ``seqs``. Counted in
``frames_resent_total``.

open3d (rendering, PNG reading) is needed here and nowhere in the API. Settings:
:class:`fusemap.runtime.settings.SourceServiceSettings`.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from fusemap.jobs.options import GRAVITY, POSES, one_of
from fusemap.runtime.bus import publish
from fusemap.runtime.logs import log_event
from fusemap.sequence import (
    SEQUENCE_FILE, OutsideRoot, SequenceError, UnknownReaderOption, detect_layout, open_sequence, reader_options,
)
from fusemap.sequence.gravity import (
    AlignedSequence, GravityError, UpEstimate, estimate_sequence_up, read_accelerometer,
)
from fusemap.sequence.odometry import OdometrySequence, ReposedSequence
from fusemap.sequence.rosbag import METADATA_FILE
from fusemap.sim.generate import GenerationCancelled, generate_sequence
from fusemap.sim.pose_noise import POSE_NOISE
from fusemap.sim.scenes import parse_scene
from fusemap.sim.world import World
from fusemap.runtime.service import Service, run_service
from fusemap.runtime.settings import SourceServiceSettings
from fusemap.runtime.wire import frame_message, job_control
from fusemap.types.units import parse_size
from proto import ErrorReply, FrameError, FusedProgress, ProtoError, SourceRequest, SourceStatus, keys

SYNTHETIC_OPTIONS = {"seed", "frames", "size", "time", "window", "fusion", "poses", "pose_noise", "gravity"}
ACCELEROMETER_FILE = "accelerometer.txt"  # TUM's, beside rgb.txt: what options.gravity "imu" reads
DEFAULT_SIZE = "320x240"         # a scene's frame size when the job names none
KEEP_ENDED = 256                 # ended streams kept to answer status queries
REPUBLISH_AFTER = 5.0            # seconds a full window waits with nothing fused before its frames go out again
MAX_PIXELS_VARIABLE = "FUSEMAP_SOURCE_MAX_JOB_PIXELS"


def fused_seq(payload: bytes, job: str) -> int:
    """The seq of a FusedDetections of ``job``, all that back-pressure needs: the envelope, the
    job and the seq are checked, the detections are not decoded (the mapper validates the whole
    message). Raises ProtoError like the full decoder."""
    progress = FusedProgress.decode(payload)
    if progress.job != job:
        raise ProtoError("job", "does not match the key's job")
    return progress.seq


def frame_error_seq(payload: bytes, job: str) -> int:
    """The seq of a FrameError of ``job`` (the whole message is small: decoded and checked)."""
    err = FrameError.decode(payload)
    if err.job != job:
        raise ProtoError("job", "does not match the key's job")
    return err.seq


class Refused(Exception):
    """A request the service will not serve: the ErrorReply code, field and problem."""

    def __init__(self, code: str, field: str, problem: str):
        self.code, self.field, self.problem = code, field, problem
        super().__init__(problem)


class Cancelled(Exception):
    """The job was cancelled (or the service stopped) while its source was being prepared."""


@dataclass
class Resend:
    """One re-send of some of a job's frames (a SourceRequest with ``seqs``)."""

    request: SourceRequest
    seqs: np.ndarray                             # ascending, unique
    sequence: object | None = None               # the source, when the request opened it
    fused: set = field(default_factory=set)      # of ``seqs``, those seen fused since it began
    cancel: threading.Event = field(default_factory=threading.Event)
    changed: threading.Condition = field(default_factory=threading.Condition)
    thread: threading.Thread | None = None

    def __post_init__(self):
        self.wanted = frozenset(int(s) for s in self.seqs)

    def wake(self) -> None:
        with self.changed:
            self.changed.notify_all()


@dataclass
class Stream:
    """One job's stream of frames."""

    request: SourceRequest
    path: Path | None = None                     # the sequence folder (synthetic: once rendered)
    sequence: object | None = None               # the opened fusemap.sequence.Sequence
    state: str = "opening"
    frames_total: int | None = None
    frames_sent: int = 0
    fused: set = field(default_factory=set)
    error: str = ""
    ground_truth: dict | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None
    # notified when a frame of the job is fused, on a cancel and when the service stops: the
    # sender waits on it for the window to free, instead of polling
    changed: threading.Condition = field(default_factory=threading.Condition)
    resends: list = field(default_factory=list)  # the re-sends under way
    poses: list | None = None                    # with options.poses "odometry": the poses streamed, for re-sends
    gravity: UpEstimate | None = None            # with options.gravity: the job's "up", for re-sends

    def wake(self) -> None:
        with self.changed:
            self.changed.notify_all()

    @property
    def job(self) -> str:
        return self.request.job

    @property
    def ended(self) -> bool:
        return self.state in ("ended", "failed", "cancelled")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def check_pixels(frames: int, width: int, height: int, cap: int, field: str, what: str) -> None:
    """Refused(bad_request, ``field``) when ``frames`` x ``width`` x ``height`` exceeds ``cap``."""
    pixels = int(frames) * int(width) * int(height)
    if pixels > cap:
        raise Refused("bad_request", field,
                      f"{what}: {frames} frames of {width}x{height} are {pixels:,} pixels, more than the "
                      f"{cap:,} one job may stream ({MAX_PIXELS_VARIABLE})")


def check_synthetic(request: SourceRequest, max_pixels: int | None = None) -> tuple[int, tuple[int, int]]:
    """The scene name and the synthetic options checked, and the job's size against
    ``max_pixels``; Refused(bad_request) naming the field. Returns the frame count (the scene's
    default when the options name none) and the (width, height); nothing is rendered."""
    try:
        parse_scene(request.source)
    except ValueError as e:
        raise Refused("bad_request", "source", str(e)) from None
    o = request.options
    unknown = set(o) - SYNTHETIC_OPTIONS
    if unknown:
        raise Refused("bad_request", "options", f"unknown option(s) {sorted(unknown)}")
    if "seed" in o and not _is_int(o["seed"]):
        raise Refused("bad_request", "options.seed", "must be an integer")
    if "frames" in o and (not _is_int(o["frames"]) or not 1 <= o["frames"] <= 2000):
        raise Refused("bad_request", "options.frames", "must be an integer from 1 to 2000")
    try:
        size = parse_size(o.get("size", DEFAULT_SIZE))
    except ValueError as e:
        raise Refused("bad_request", "options.size", str(e)) from None
    if "time" in o and o["time"] not in ("day", "night"):
        raise Refused("bad_request", "options.time", "must be 'day' or 'night'")
    if "pose_noise" in o and o["pose_noise"] not in POSE_NOISE:
        raise Refused("bad_request", "options.pose_noise", "must be 'none' or 'odometry'")
    check_poses(o)
    # the default frame count is the room's loop length: the layout only (tens of ms), no rendering
    frames = o["frames"] if "frames" in o else World.build(request.source, o.get("seed", 0),
                                                           o.get("time")).default_frame_count()
    if max_pixels is not None:
        where = "options.frames" if "frames" in o else "options.size" if "size" in o else "source"
        check_pixels(frames, *size, max_pixels, where, request.source)
    return frames, size


def check_poses(options: dict) -> None:
    """Refused(bad_request) naming ``options.poses`` or ``options.gravity`` unless each is absent or
    one of the values :class:`fusemap.jobs.options.JobOptions` takes."""
    for name, values in (("poses", POSES), ("gravity", GRAVITY)):
        if name in options and options[name] not in values:
            raise Refused("bad_request", f"options.{name}", one_of(values))


def accelerometer_of(seq) -> Path | None:
    """The sequence's ``accelerometer.txt`` (TUM's), when it has one inside its root (OutsideRoot
    when it is a link out of it); None otherwise."""
    path = Path(seq.path) / ACCELEROMETER_FILE
    if not path.is_file():
        return None
    return seq.within.check_now(path, "accelerometer")


def job_gravity(seq, method: str, first: bool = False) -> UpEstimate:
    """The job's "up" in ``seq``'s map frame by ``method`` (options.gravity), from the
    sequence's accelerometer.txt too where it has one; Refused naming ``options.gravity`` when
    it cannot be estimated (the stream fails with those words)."""
    try:
        path = accelerometer_of(seq)
        accelerometer = read_accelerometer(path) if path is not None else None
        return estimate_sequence_up(seq, method, accelerometer, first=first)
    except (GravityError, OutsideRoot) as e:
        text = e.relative_to(seq.within.root) if isinstance(e, OutsideRoot) and seq.within else str(e)
        raise Refused("bad_sequence", "options.gravity", f"options.gravity {method!r}: {text}") from None


def estimates_poses(request: SourceRequest) -> bool:
    """The job's poses come from odometry (``options.poses: "odometry"``), not the recording."""
    return request.options.get("poses", "recording") == "odometry"


def with_poses(request: SourceRequest, seq, poses: list | None = None, gravity: UpEstimate | None = None):
    """The job's frames with the poses its options ask for: a synthetic scene's reported ones
    drifting (``pose_noise: "odometry"``), then, with ``poses: "odometry"``, RGB-D odometry's
    from the first frame's reported pose on (``poses``: those an earlier stream of the job
    estimated, so a re-send gives the frames the poses they had), then, with ``gravity``, in a
    gravity-aligned map frame (:class:`AlignedSequence`; ``gravity``: the estimate an earlier
    stream of the job made, else estimated now, Refused naming ``options.gravity`` when it cannot be)."""
    o = request.options
    if request.kind == "synthetic" and o.get("pose_noise", "none") != "none":
        world = World.build(request.source, o.get("seed", 0), o.get("time"))
        seq = ReposedSequence(seq, world.reported_trajectory(len(seq), o["pose_noise"]))
    if estimates_poses(request):
        # a recording without poses (opened so for this job): odometry's start at the identity
        first = "identity" if getattr(seq, "metadata", {}).get("poses") == "none" else "recording"
        seq = ReposedSequence(seq, poses) if poses is not None and len(poses) == len(seq) else \
            OdometrySequence(seq, first_pose=first)
    method = o.get("gravity", "recording")
    if method != "recording":
        # odometry's poses are known in order: its first frames give the estimate
        seq = AlignedSequence(seq, gravity if gravity is not None else
                              job_gravity(seq, method, first=isinstance(seq, OdometrySequence)))
    return seq


def poses_optional(path: Path) -> bool:
    """Whether the reader of the sequence at ``path`` can open it without poses (``poses_required``:
    TUM's, a bag's); False where its layout cannot be told (``open_sequence`` then says why)."""
    root = path.parent if path.name in (SEQUENCE_FILE, METADATA_FILE) and path.is_file() else path
    try:
        return "poses_required" in reader_options(detect_layout(root))
    except SequenceError:
        return False


def odometry_of(seq) -> OdometrySequence | None:
    """The OdometrySequence ``with_poses`` put under ``seq``, if any."""
    while seq is not None and not isinstance(seq, OdometrySequence):
        seq = getattr(seq, "inner", None)
    return seq


class SourceService(Service):
    name = "source"
    settings_class = SourceServiceSettings

    def __init__(self, settings: SourceServiceSettings | None = None, **kw):
        super().__init__(settings, **kw)
        self.data_root = Path(self.settings.data_root).resolve()
        self.data_root.mkdir(parents=True, exist_ok=True)
        self.max_pixels = int(self.settings.source_max_job_pixels)
        self.lock = threading.RLock()
        self.streams: OrderedDict[str, Stream] = OrderedDict()
        self._cache_locks: dict[Path, threading.Lock] = {}
        self.metrics.set("streams", 0, help="jobs being streamed")
        self.metrics.inc("frames_resent_total", 0, help="frames published again on a re-send request")
        self.declare(self.session.declare_subscriber(keys.ALL_JOB_FUSED, self._on_fused))
        self.declare(self.session.declare_subscriber(keys.ALL_JOB_ERRORS, self._on_frame_error))
        self.declare(self.session.declare_subscriber(keys.ALL_JOB_LIFECYCLE, self._on_control))
        self.declare(self.session.declare_queryable(keys.ALL_JOB_SOURCE, self._on_status_query))
        self.declare(self.session.declare_queryable(keys.source_open(self.instance), self._on_open))
        self.announce()

    # -- opening -----------------------------------------------------------------------------
    def _on_open(self, query) -> None:
        key = str(query.key_expr)
        try:
            request = SourceRequest.decode(query.payload.to_bytes() if query.payload is not None else b"")
        except ProtoError as e:
            self.bad_message(key, e)
            query.reply_err(ErrorReply(str(e), e.field).encode())
            return
        try:
            if request.seqs is not None:
                stream = self._resend(request)
            else:
                stream = self._start(request)
        except Refused as e:
            query.reply_err(ErrorReply(e.problem, e.field, e.code).encode())
            return
        except Exception as e:            # never let one request stop the service
            log_event(self.log, logging.ERROR, "open failed", job=request.job, error=str(e))
            query.reply_err(ErrorReply(f"could not open the source: {self._relative(str(e))}", "source",
                                       "internal").encode())
            return
        query.reply(key, self._status(stream).encode())

    def _start(self, request: SourceRequest) -> Stream:
        """The job's stream: the one already started (a repeated request), or a new one."""
        with self.lock:
            stream = self.streams.get(request.job)
        if stream is not None:
            return stream
        stream = self._open(request)
        with self.lock:
            if request.job in self.streams:
                return self.streams[request.job]
            self.streams[request.job] = stream
            stream.thread = threading.Thread(target=self._run, args=(stream,), name=f"source-{request.job}",
                                             daemon=True)
            stream.thread.start()
            self._forget_old()
        return stream

    def _open(self, request: SourceRequest) -> Stream:
        """A new stream, its request checked (and a sequence opened); Refused otherwise."""
        stream = Stream(request)
        check_poses(request.options)
        imu = request.options.get("gravity") == "imu"
        if request.kind == "synthetic":
            if imu:
                raise Refused("bad_request", "options.gravity", "'imu' reads a recording's accelerometer: a "
                                                                "synthetic scene has none (its world is level)")
            stream.frames_total, _ = check_synthetic(request, self.max_pixels)
            return stream
        stream.path = self._resolve(request.source)
        stream.sequence = self._open_sequence(stream.path, request.options.get("reader"), estimates_poses(request))
        stream.frames_total = len(stream.sequence)
        check_pixels(stream.frames_total, stream.sequence.width, stream.sequence.height, self.max_pixels,
                     "source", request.source)
        if imu:
            try:
                found = accelerometer_of(stream.sequence)
            except OutsideRoot as e:
                raise Refused("refused", "options.gravity", e.relative_to(self.data_root)) from None
            if found is None:
                raise Refused("bad_request", "options.gravity",
                              f"'imu' reads TUM's {ACCELEROMETER_FILE}: {request.source} has none "
                              f"(use 'planes' or 'auto')")
        return stream

    def _open_sequence(self, path: Path, reader: dict | None = None, without_poses: bool = False):
        """The sequence at ``path``, every file of it inside the data root, read with the job's
        reader options (``options.reader``: checked by the coordinator; ``intrinsics`` as
        [fx, fy, cx, cy]); Refused otherwise, an option its layout does not take naming it.
        ``without_poses`` (the job's ``options.poses`` is ``"odometry"``): a recording without
        poses opens, at the identity, where its reader can open one so."""
        options = dict(reader or {})
        if without_poses and poses_optional(path):
            options["poses_required"] = False
        if "intrinsics" in options:
            fx, fy, cx, cy = (float(v) for v in options["intrinsics"])
            options["intrinsics"] = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        try:
            return open_sequence(path, within=self.data_root, **options)
        except UnknownReaderOption as e:
            raise Refused("bad_request", f"options.reader.{e.option}", str(e)) from None
        except OutsideRoot as e:
            raise Refused("refused", "source", e.relative_to(self.data_root)) from None
        except SequenceError as e:
            raise Refused("bad_sequence", "source", e.relative_to(self.data_root)) from None

    def _relative(self, text: str) -> str:
        """A message with the data root's own path taken out (clients name paths relative to it)."""
        root = str(self.data_root)
        return text.replace(root + os.sep, "").replace(root, ".")

    def _describe(self, error: Exception) -> str:
        """An error's message as a client may read it: paths relative to the data root."""
        if isinstance(error, SequenceError):
            return self._relative(error.relative_to(self.data_root))
        return self._relative(str(error))

    def _resolve(self, source: str) -> Path:
        """The sequence folder ``source`` names under the data root, as named (its symbolic
        links not followed, so messages name it as the client did); refused when, resolved, it
        escapes the data root."""
        named = self.data_root / source
        candidate = named.resolve()
        if candidate != self.data_root and self.data_root not in candidate.parents:
            raise Refused("refused", "source", f"{source!r}: paths outside the data root are refused")
        if not candidate.exists():
            raise Refused("not_found", "source", f"no sequence {source!r} under the data root")
        return named

    def _synthetic(self, request: SourceRequest, stop: Callable[[], bool]) -> Path:
        """The scene rendered into the cache (once per scene, seed, size, frames and time).

        ``stop`` is asked while waiting for another job rendering the same scene and before each
        frame rendered: Cancelled when it says so (the half-written cache has no
        ``sequence.json``, so it is rendered again next time)."""
        o = request.options
        size = parse_size(o.get("size", DEFAULT_SIZE))
        name = (f"{request.source.replace(':', '_')}-s{o.get('seed', 0)}-{size[0]}x{size[1]}"
                f"-f{o.get('frames', 'all')}-{o.get('time', 'auto')}")
        path = self.data_root / "cache" / "synthetic" / name
        with self.lock:
            lock = self._cache_locks.setdefault(path, threading.Lock())
        while not lock.acquire(timeout=0.1):
            if stop():
                raise Cancelled()
        try:
            if not (path / "sequence.json").is_file():
                try:
                    generate_sequence(request.source, path, o.get("seed", 0), o.get("frames"), size, o.get("time"),
                                      overwrite=True, progress=False, cancel=stop)
                except GenerationCancelled:
                    raise Cancelled() from None
        finally:
            lock.release()
        return path

    # -- streaming ---------------------------------------------------------------------------
    def _run(self, stream: Stream) -> None:
        request = stream.request
        self._count_streams()
        try:
            if stream.sequence is None:
                stream.path = self._synthetic(request, lambda: stream.cancel.is_set() or self.stopped.is_set())
                stream.sequence = open_sequence(stream.path, within=self.data_root)
            seq = with_poses(request, stream.sequence)
            if isinstance(seq, AlignedSequence):
                stream.gravity = seq.estimate
                log_event(self.log, logging.INFO, "gravity", job=request.job, method=seq.estimate.method,
                          tilt_deg=round(float(np.degrees(np.arccos(np.clip(seq.estimate.up[2], -1, 1)))), 3),
                          support=seq.estimate.support)
            stream.frames_total = len(seq)
            stream.ground_truth = seq.ground_truth
            if stream.cancel.is_set():
                raise Cancelled()
            stream.state = "streaming"
            self._announce(stream)
            sent = self._send_frames(stream, seq)
            if odometry_of(seq) is not None:
                stream.poses = odometry_of(seq).poses
            if not sent:
                raise Cancelled()
            self.metrics.inc("jobs_streamed_total", help="jobs streamed to their end")
            self._finish(stream, "ended")
        except Cancelled:
            if self.stopped.is_set() and not stream.cancel.is_set():
                stream.error = f"the source service {self.instance} stopped while preparing the job"
                self._finish(stream, "failed")
            else:
                self._finish(stream, "cancelled")
        except Exception as e:  # the stream fails with its reason; the service goes on
            log_event(self.log, logging.ERROR, "stream failed", job=request.job, error=str(e))
            stream.error = self._describe(e)
            self._finish(stream, "failed")
        finally:
            stream.sequence = None
            self._count_streams()

    def _count_streams(self) -> None:
        with self.lock:
            self.metrics.set("streams", sum(not s.ended for s in self.streams.values()))

    def _wait_window(self, changed: threading.Condition, in_flight: Callable[[], int], fused: Callable[[], int],
                     window: int, timeout: float, cancel: threading.Event, progress: list,
                     republish_after: float | None = None) -> bool:
        """Wait until fewer than ``window`` frames are in flight (sent, not seen fused), the job
        is cancelled or the service stops; RuntimeError after ``timeout`` seconds with no frame
        fused. ``progress`` holds [time of the last progress, fused count then, time of the last
        re-publish] across calls. With ``republish_after``: True, still full, once that long has
        passed with nothing fused (since the last progress or re-publish), so that the caller
        publishes the frames in flight again (a fusion that was killed lost them)."""
        with changed:
            while in_flight() >= window and not cancel.is_set() and not self.stopped.is_set():
                if fused() != progress[1]:
                    progress[:2] = [time.monotonic(), fused()]
                now = time.monotonic()
                left = timeout - (now - progress[0])
                if left <= 0:
                    raise RuntimeError(f"no frame fused for {timeout:.0f} s (is the fusion service up?)")
                if republish_after is not None and now - max(progress[0], progress[2]) >= republish_after:
                    progress[2] = now
                    return True
                changed.wait(min(left, 1.0))   # woken by a fused frame, a cancel or a stop
        if self.stopped.is_set():
            raise RuntimeError(f"the source service {self.instance} stopped while streaming the job")
        return False

    def _send_frames(self, stream: Stream, seq) -> bool:
        """Publish the frames with back-pressure; False when the job was cancelled on the way."""
        window, timeout = stream.request.window, stream.request.stall_timeout
        progress = [time.monotonic(), 0, 0.0]
        in_flight: dict[int, bytes] = {}    # sent, not seen fused: published again if fusion lost them
        for i, frame in enumerate(seq):  # the next frame is read while the window is still full
            while self._wait_window(stream.changed, lambda: stream.frames_sent - len(stream.fused),
                                    lambda: len(stream.fused), window, timeout, stream.cancel, progress,
                                    republish_after=REPUBLISH_AFTER):
                self._republish(stream, in_flight)
            if stream.cancel.is_set():
                return False
            in_flight[i] = self._publish_frame(stream.request, i, frame)
            with stream.changed:
                for q in [q for q in in_flight if q in stream.fused]:
                    del in_flight[q]
            stream.frames_sent += 1
            self.metrics.inc("frames_sent_total", help="frames published")
            self._announce(stream, progress=True)
        return True

    def _publish_frame(self, request: SourceRequest, position: int, frame) -> bytes:
        """A frame of the request's job on its frames key, numbered by its position in the sequence,
        with the job's token (fusion fuses no frame without it); its payload."""
        msg = frame_message(request.job, frame, token=request.token)
        msg.seq = int(position)
        payload = msg.encode()
        self._publish(keys.frames(request.job), payload)
        return payload

    def _republish(self, stream: Stream, in_flight: dict[int, bytes]) -> None:
        """The frames of a full window that nothing has been fused of for REPUBLISH_AFTER seconds,
        published again: a fusion service killed mid-frame lost them (a live one fuses a frame
        once and answers a repeat from its replay cache)."""
        with stream.changed:
            again = sorted(q for q in in_flight if q not in stream.fused)
        for q in again:
            self._publish(keys.frames(stream.job), in_flight[q])
        self.metrics.inc("frames_republished_total", len(again),
                         help="frames of a stalled window published again (fusion lost them)")
        log_event(self.log, logging.WARNING, "window stalled: frames in flight published again", job=stream.job,
                  seqs=[int(q) for q in again])

    # -- re-sending --------------------------------------------------------------------------
    def _resend(self, request: SourceRequest) -> Stream:
        """Start re-sending ``request.seqs`` of the job; the job's stream (adopted, state
        ``ended``, when this instance never streamed it). Refused for seqs outside the source."""
        with self.lock:
            stream = self.streams.get(request.job)
        opened = None
        if stream is None:
            opened = self._open(request)          # checked as a new job; a sequence is opened here
            opened.state, opened.frames_sent = "ended", opened.frames_total
        total = stream.frames_total if stream is not None else opened.frames_total
        seqs = np.unique(np.asarray(request.seqs, np.int64))
        outside = seqs[(seqs < 0) | (seqs >= (total or 0))]
        if total is None or len(outside):
            shown = ", ".join(str(int(s)) for s in outside[:5]) + (", ..." if len(outside) > 5 else "")
            raise Refused("bad_request", "seqs", f"seqs {shown} are outside the source's frames "
                                                 f"(0..{(total or 0) - 1} of {total or 0})")
        with self.lock:
            if stream is None:
                stream = self.streams.setdefault(request.job, opened)
                self._forget_old()
            resend = Resend(request, seqs, opened.sequence if opened is not None and stream is opened else None)
            stream.resends.append(resend)
        resend.thread = threading.Thread(target=self._run_resend, args=(stream, resend),
                                         name=f"resend-{request.job}", daemon=True)
        resend.thread.start()
        log_event(self.log, logging.INFO, "re-send", job=request.job, frames=len(seqs), adopted=opened is not None)
        return stream

    def _resend_source(self, stream: Stream, resend: Resend):
        """The source to re-send from: the one the request opened, the sequence, or the cache."""
        request = resend.request
        if resend.sequence is not None:
            seq = resend.sequence
        elif request.kind == "synthetic":
            path = self._synthetic(request, lambda: resend.cancel.is_set() or self.stopped.is_set())
            seq = open_sequence(path, within=self.data_root)
        else:
            seq = self._open_sequence(self._resolve(request.source), request.options.get("reader"),
                                      estimates_poses(request))
        return with_poses(request, seq, stream.poses, stream.gravity)

    def _run_resend(self, stream: Stream, resend: Resend) -> None:
        request, sent = resend.request, 0
        try:
            seq = self._resend_source(stream, resend)
            if stream.ground_truth is None:
                stream.ground_truth = seq.ground_truth
            progress = [time.monotonic(), 0]
            for s in resend.seqs:
                self._wait_window(resend.changed, lambda: sent - len(resend.fused), lambda: len(resend.fused),
                                  request.window, request.stall_timeout, resend.cancel, progress)
                if resend.cancel.is_set():
                    break
                self._publish_frame(request, int(s), seq.frame(int(s)))
                sent += 1
                self.metrics.inc("frames_resent_total", help="frames published again on a re-send request")
            log_event(self.log, logging.INFO, "re-send done", job=stream.job, frames=sent, asked=len(resend.seqs),
                      cancelled=resend.cancel.is_set() or None)
        except Cancelled:
            log_event(self.log, logging.INFO, "re-send cancelled", job=stream.job, frames=sent)
        except Refused as e:
            log_event(self.log, logging.ERROR, "re-send failed", job=stream.job, frames=sent, error=e.problem)
        except Exception as e:            # the re-send stops; the stream's state stays as it was
            log_event(self.log, logging.ERROR, "re-send failed", job=stream.job, frames=sent, error=self._describe(e))
            self.metrics.inc("resends_failed_total", help="re-sends that stopped on an error")
        finally:
            resend.sequence = None
            with self.lock:
                if resend in stream.resends:
                    stream.resends.remove(resend)
            self._announce(stream)

    def _finish(self, stream: Stream, state: str) -> None:
        stream.state = state
        self._announce(stream)
        log_event(self.log, logging.INFO, "stream ended", job=stream.job, state=state, frames=stream.frames_sent,
                  error=stream.error or None)

    def _status(self, stream: Stream, progress: bool = False) -> SourceStatus:
        """The stream's status; a progress update leaves the ground truth out."""
        return SourceStatus(stream.job, stream.state, stream.frames_total, stream.frames_sent, stream.error,
                            None if progress else stream.ground_truth, self.instance)

    def _announce(self, stream: Stream, progress: bool = False) -> None:
        try:
            self._publish(keys.source_status(stream.job), self._status(stream, progress).encode())
        except Exception as e:            # the session is gone: the API sees the liveliness token go
            log_event(self.log, logging.WARNING, "could not publish a status", job=stream.job, error=str(e))

    def _publish(self, key: str, payload: bytes) -> None:
        publish(self.session, key, payload)

    def _forget_old(self) -> None:
        """Keep at most KEEP_ENDED ended streams (oldest dropped first); called under the lock."""
        ended = [j for j, s in self.streams.items() if s.ended and not s.resends]
        for job in ended[:max(0, len(ended) - KEEP_ENDED)]:
            del self.streams[job]

    # -- the bus -----------------------------------------------------------------------------
    def _stream_of(self, key: str) -> Stream | None:
        try:
            job = keys.parse_job(key)
        except ValueError:
            return None
        with self.lock:
            return self.streams.get(job)

    def _on_fused(self, sample) -> None:
        self._frame_done(sample, fused_seq)

    def _on_frame_error(self, sample) -> None:
        """A frame fusion could not fuse is done too: it no longer holds a place in the window
        (else a job whose every frame fails would stall for the stall timeout)."""
        self._frame_done(sample, frame_error_seq)

    def _frame_done(self, sample, seq_of) -> None:
        """Back-pressure: the frame of ``seq_of(payload, job)`` left the window."""
        key = str(sample.key_expr)
        stream = self._stream_of(key)
        if stream is None or (stream.ended and not stream.resends):
            return                        # not ours: no need to decode it
        try:
            seq = seq_of(sample.payload.to_bytes(), stream.job)
        except (ProtoError, ValueError):
            return                        # the mapper counts malformed fused messages
        if not stream.ended:
            with stream.changed:
                stream.fused.add(seq)
                stream.changed.notify_all()
        for resend in list(stream.resends):
            if seq in resend.wanted:
                with resend.changed:
                    resend.fused.add(seq)
                    resend.changed.notify_all()

    def _on_control(self, sample) -> None:
        key = str(sample.key_expr)
        stream = self._stream_of(key)
        if stream is None:
            return
        try:
            msg = job_control(key, sample.payload.to_bytes())
        except (ProtoError, ValueError) as e:
            self.bad_message(key, e)
            return
        if msg.action == "cancel":
            stream.cancel.set()
            stream.wake()
            for resend in list(stream.resends):
                resend.cancel.set()
                resend.wake()

    def _on_status_query(self, query) -> None:
        parts = str(query.key_expr).split("/")
        with self.lock:
            if len(parts) == 4 and parts[2] in ("*", "**"):
                streams = list(self.streams.values())
            else:
                stream = self._stream_of(str(query.key_expr))
                streams = [stream] if stream is not None else []
                if stream is None:          # this instance streams no such job (it may have restarted)
                    query.reply_err(ErrorReply(f"no stream of job {parts[2]!r} here", "job", "not_found").encode())
        for s in streams:
            query.reply(keys.source_status(s.job), self._status(s).encode())

    def close(self) -> None:
        """Stop: a stream under way fails saying the service stopped (a cancel is the client's)."""
        self.stopped.set()
        with self.lock:
            streams = list(self.streams.values())
        resends = [r for s in streams for r in list(s.resends)]
        for s in streams:
            s.wake()
        for r in resends:
            r.wake()
        threads = [s.thread for s in streams if s.thread is not None] + [r.thread for r in resends if r.thread]
        for t in threads:
            t.join(timeout=2)
        super().close()


def main() -> None:
    run_service(SourceService)


if __name__ == "__main__":
    main()

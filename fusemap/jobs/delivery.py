"""A job's delivery as a pure state machine: events in, actions out; no bus, no threads, no clock.

The coordinator (:mod:`fusemap.jobs.coordinator`) feeds a :class:`Delivery` what it hears of the
job — the source's status and whether it is alive, each fused frame and each frame fusion could
not fuse (FrameError), the mapper's snapshots, a cancel — and calls :meth:`Delivery.tick` with the
time; it carries out the :data:`Action` s it gets back (publish the end-of-stream again, ask the
source to re-send frames, poll the source, query the map, end the job). Time is an argument, so
the tests drive every path of the protocol (docs/architecture.md, "Delivery") without a bus.

The phases of a scene's or a sequence's job:

``STREAMING``
    the source publishes the frames. It ends the stream (``DRAINING``), fails or is cancelled
    (the job ends so), or goes away: its liveliness gone for ``source_lost`` seconds fails the
    job; an instance that is up but has said nothing of the job for as long, and answers a poll
    that it has no such stream, lost its stream (it restarted): the delivery takes over every
    frame of the source (``MAPPING``). A poll that gets no answer at all (a busy source) is no
    reason to take over.
``DRAINING``
    after the source's end-of-stream: until every frame sent is fused, failed or skipped (fusion's
    keyframe policy, a live job's lag bound: a skipped frame is done with, never mapped), or nothing was
    heard of the job for ``min(stall_timeout, resend_wait)`` seconds (a frame lost before fusion,
    which the re-send rounds bring again).
``MAPPING``
    the end-of-stream again every ``eos_interval`` seconds with the seqs that will never come
    (failed, skipped, given up) as ``skip``; the map queried; when the mapper names ``missing`` seqs that did not fail in fusion
    and the job has been quiet for ``resend_wait`` seconds, a re-send round, at most
    ``resend_rounds`` of them, then those seqs are given up (skipped); the map asked every
    ``map_poll`` seconds; the complete map decides
    the end state (:func:`delivery_verdict`); no progress (no fused message, no frame integrated)
    for ``map_timeout`` seconds fails the job.
``LIVE``
    a robot bridge streams: the map queried every ``live_poll`` seconds until it is complete (no
    source to re-send from). The bridge's end-of-stream (:meth:`Delivery.bridge_end`, refused when
    it announces fewer frames than have been fused) goes to the mapper, and again when a snapshot
    says the mapper does not know it or a frame failed or was skipped since it went out; no frame (fused or failed) for ``live_idle`` seconds ends the
    job ``failed``, saying so, so a bridge that went away holds no slot for ever.
``CANCELLING``
    a user cancelled while the source streamed: its stream is told to stop, and the job ends
    ``cancelled`` when the source says it stopped (or ended, or failed), is gone, or after
    ``source_poll`` seconds. A cancel in any other phase ends the job at once.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from fusemap.jobs.model import JobState
from fusemap.runtime.seq_ranges import compact_ranges


@dataclass(frozen=True)
class Timing:
    """The delivery's waits, seconds (docs/configuration.md names their settings)."""

    stall_timeout: float = 120.0      # DRAINING waits at most this long for the last frames
    map_timeout: float = 60.0         # MAPPING: no progress for this long fails the job
    eos_interval: float = 2.0         # MAPPING: the end-of-stream again this often
    resend_rounds: int = 3            # MAPPING: re-send rounds before giving up on lost frames
    resend_wait: float = 3.0          # quiet time before a re-send round (and DRAINING's wait)
    source_lost: float = 15.0         # STREAMING: a source gone (or silent) this long
    source_poll: float = 2.0          # STREAMING: the source's status asked this often
    live_poll: float = 0.5            # LIVE: the map asked this often
    live_idle: float = 300.0          # LIVE: no frame for this long ends the job (0: never)
    map_poll: float = 0.2             # MAPPING: the map asked this often


class Phase(str, enum.Enum):
    STREAMING = "streaming"
    DRAINING = "draining"
    MAPPING = "mapping"
    LIVE = "live"
    CANCELLING = "cancelling"
    ENDED = "ended"


# -- actions ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PublishEndOfStream:
    """Publish the job's end-of-stream control: ``frames`` sent, ``skip`` the seqs that will never come."""

    frames: int
    skip: tuple[int, ...]


@dataclass(frozen=True)
class Resend:
    """Ask a live source instance (the job's own when it is up) to publish these frames again;
    ``unsent`` names the frames of a round no source instance was up to re-send (``seqs`` empty)."""

    seqs: tuple[int, ...]
    round: int
    unsent: tuple[int, ...] = ()


@dataclass(frozen=True)
class GiveUp:
    """These lost frames are no longer re-sent (the map completes without them): a log line."""

    seqs: tuple[int, ...]
    rounds: int


@dataclass(frozen=True)
class PublishCancel:
    """Publish the job's cancel control (its stream stops)."""


@dataclass(frozen=True)
class PollSource:
    """Ask the source service where the job stands (a status message may have been missed)."""


@dataclass(frozen=True)
class QueryMap:
    """Ask the mapper for the job's snapshot; its answer comes back as :meth:`Delivery.snapshot`."""


@dataclass(frozen=True)
class TakeOver:
    """The source lost the job's stream: the delivery brings every frame of the source (a log line)."""

    sent: int
    total: int


@dataclass(frozen=True)
class End:
    """The job ends in ``state`` with ``error``."""

    state: JobState
    error: str | None = None


Action = PublishEndOfStream | Resend | GiveUp | PublishCancel | PollSource | QueryMap | TakeOver | End
TERMINAL_SOURCE_STATES = ("ended", "failed", "cancelled")


@dataclass
class Delivery:
    """One job's delivery. Counters (what :class:`~fusemap.jobs.model.Job` reports) are plain
    attributes; events are the methods; each returns the actions to carry out, in order."""

    timing: Timing
    now: float                                   # when the job started (the clock the caller uses)
    live: bool = False
    source_instance: str = ""
    phase: Phase = Phase.STREAMING
    # what the source said
    source_state: str | None = None
    source_error: str | None = None
    frames_total: int | None = None
    frames_sent: int = 0
    source_heard: float = 0.0
    source_alive: bool = True                    # the job's own source instance holds its token
    any_source_alive: bool = True                # some source instance does (a re-send can go there)
    lost_since: float | None = None
    last_poll: float = 0.0
    unaware_at: float | None = None             # when a source poll was last answered "no such stream"
    # what fusion and the mapper said
    fused_seqs: set = field(default_factory=set)
    failed_seqs: set = field(default_factory=set)
    skipped_seqs: set = field(default_factory=set)   # fusion skipped them (keyframe policy, lag bound): never mapped
    skipped_lag: int = 0                             # of them, those skipped for the live job's lag bound
    frame_error: str | None = None
    heard: float = 0.0                           # when a fused message or a FrameError last came
    frames_integrated: int | None = None
    frames_resent: int = 0
    given_up: set = field(default_factory=set)
    missing_seqs: set = field(default_factory=set)
    missing_unknown: int = 0
    # MAPPING's clocks
    rounds: int = 0
    last_eos: float | None = None
    eos_skip: set = field(default_factory=set)   # the seqs the last end-of-stream said will never come
    last_round: float = 0.0
    progress: float = 0.0
    map_frames: int = -1
    last_query: float | None = None
    cancelled_at: float | None = None

    def __post_init__(self):
        self.source_heard = self.heard = self.last_poll = self.now
        if self.live:
            self.phase = Phase.LIVE

    @property
    def ended(self) -> bool:
        return self.phase is Phase.ENDED

    # -- events -------------------------------------------------------------------------------
    def source_status(self, state: str, sent: int, total: int | None, error: str, now: float) -> list:
        """A SourceStatus of the job from its own instance (or a poll's answer)."""
        self.source_heard = now
        if total is not None:
            self.frames_total = total
        self.frames_sent = max(self.frames_sent, sent)
        if self.source_state not in TERMINAL_SOURCE_STATES:
            self.source_state = state
            if state == "failed":
                self.source_error = error or "the source failed"
        if self.phase is Phase.CANCELLING:
            return self._cancelling(now)
        return self._streaming(now) if self.phase is Phase.STREAMING else []

    def source_unaware(self, now: float) -> list:
        """A poll of the job's status answered by the source service, but with no stream of the
        job (every instance that answered said it has none)."""
        self.unaware_at = now
        return []

    def sources(self, own_alive: bool, any_alive: bool, now: float) -> list:
        """Which source instances hold their liveliness token (the job's own, any)."""
        self.source_alive, self.any_source_alive = own_alive, any_alive
        if self.phase is Phase.CANCELLING:
            return self._cancelling(now)
        return self._streaming(now) if self.phase is Phase.STREAMING else []

    def fused(self, seq: int, now: float) -> bool:
        """A fused message of the job; True the first time its seq is fused (a replay is only
        progress)."""
        self.heard = now
        if seq in self.fused_seqs:
            return False
        self.fused_seqs.add(seq)
        self.failed_seqs.discard(seq)            # fused after all (sent again, fused this time)
        self.skipped_seqs.discard(seq)
        return True

    def skipped(self, seq: int, reason: str, now: float) -> bool:
        """A skipped frame's fused message (``reason``: ``proto.SKIP_REASONS``); True the first
        time its seq is heard of. It is done with, as a fused one is, but not in the map."""
        self.heard = now
        if seq in self.fused_seqs or seq in self.failed_seqs or seq in self.skipped_seqs:
            return False
        self.skipped_seqs.add(seq)
        self.skipped_lag += reason == "lag"
        return True

    def failed(self, seq: int, error: str, now: float) -> bool:
        """A FrameError of the job; True when its seq is newly counted as failed."""
        self.heard = now
        if seq in self.fused_seqs or seq in self.failed_seqs or seq in self.skipped_seqs:
            return False
        self.failed_seqs.add(seq)
        if self.frame_error is None:
            self.frame_error = error[:1000]
        return True

    def snapshot(self, frames: int, complete: bool, missing, now: float) -> list:
        """The mapper's answer to :class:`QueryMap` (``missing``: a sequence of seqs, or None
        when the mapper has not got the end-of-stream or does not say)."""
        if self.phase not in (Phase.MAPPING, Phase.LIVE):
            return []
        if frames != self.map_frames:
            self.map_frames, self.progress = frames, now
        self.frames_integrated = frames
        if complete:
            return self._settle(frames, missing)
        if self.phase is Phase.LIVE:
            # after the bridge's end-of-stream, a mapper that does not know it (it restarted) gets it
            # again; never more often (each restarts the mapper's grace clock)
            lacks = missing is None and self.last_eos is not None and now - self.last_eos >= self.timing.eos_interval
            # frames failed or skipped after it went out: the mapper hears of them with it again
            stale = self.last_eos is not None and self.eos_skip != self.failed_seqs | self.given_up | self.skipped_seqs
            return [self._eos(now)] if lacks or stale else []
        return self._maybe_resend(missing, now)

    def bridge_end(self, frames: int, now: float) -> list:
        """A live job's end-of-stream from its own bridge (the coordinator checked its token):
        ``frames`` sent, seqs ``0 .. frames-1``, passed on to the mapper. Refused
        (:class:`EndOfStreamRefused`) when it announces fewer frames than have already been fused
        or failed: the map it would complete is truncated. Its count is the job's frame total
        (a live job has none before)."""
        if self.phase is not Phase.LIVE:
            raise EndOfStreamRefused(f"the job is {self.phase.value}, not live")
        seen = self.fused_seqs | self.failed_seqs | self.skipped_seqs
        if seen and max(seen) >= frames:
            raise EndOfStreamRefused(f"it announces {frames} frames, but seq {max(seen)} has already been fused")
        self.frames_sent = self.frames_total = frames
        return [self._eos(now)]

    def cancel(self, now: float) -> list:
        """A user's cancel. While the source streams its stream is told to stop (``CANCELLING``
        until it has); a live bridge's job is told to stop and ends; after the source's
        end-of-stream the job just ends."""
        if self.phase is Phase.STREAMING:
            self.phase, self.cancelled_at = Phase.CANCELLING, now
            return [PublishCancel()]
        if self.phase in (Phase.ENDED, Phase.CANCELLING):
            return []
        out = [PublishCancel()] if self.phase is Phase.LIVE else []
        return out + self._end(JobState.CANCELLED)

    def tick(self, now: float) -> list:
        """Time passes: whatever is due now."""
        if self.phase is Phase.STREAMING:
            return self._streaming(now)
        if self.phase is Phase.DRAINING:
            return self._draining(now)
        if self.phase is Phase.MAPPING:
            return self._mapping(now)
        if self.phase is Phase.CANCELLING:
            return self._cancelling(now)
        if self.phase is Phase.LIVE:
            idle = self.timing.live_idle
            if idle and now - self.heard > idle:
                return self._end(JobState.FAILED, (
                    f"no frame of this live job for {idle:g} s: it ended without its end-of-stream (the bridge "
                    "stopped?); its map so far stays with the mapper"))
            if self.last_query is None or now - self.last_query >= self.timing.live_poll:
                self.last_query = now
                return [QueryMap()]
        return []

    # -- the phases ---------------------------------------------------------------------------
    def _streaming(self, now: float) -> list:
        t = self.timing
        if self.source_state == "failed":
            return self._end(JobState.FAILED, self._with_frame_errors(self.source_error or "the source failed"))
        if self.source_state == "cancelled":
            return self._end(JobState.CANCELLED)
        if self.source_state == "ended":
            self.phase = Phase.DRAINING
            return self._draining(now)
        if not self.source_alive:
            self.lost_since = self.lost_since if self.lost_since is not None else now
            if now - self.lost_since > t.source_lost:
                return self._end(JobState.FAILED, f"the source service {self.source_instance} stopped while "
                                                  "streaming the job")
        else:
            self.lost_since = None
        if now - self.last_poll <= t.source_poll:
            return []
        self.last_poll = now
        unaware = self.unaware_at is not None and self.unaware_at > self.source_heard
        if self.lost_since is None and unaware and now - self.source_heard > t.source_lost:
            return self._take_over(now)          # up, but it no longer knows the job: it restarted
        return [PollSource()]

    def _cancelling(self, now: float) -> list:
        stopped = self.source_state in TERMINAL_SOURCE_STATES or not self.source_alive
        if stopped or now - self.cancelled_at > self.timing.source_poll:
            return self._end(JobState.CANCELLED)
        return []

    def _take_over(self, now: float) -> list:
        if self.frames_total is None:
            return self._end(JobState.FAILED, f"the source service {self.source_instance} lost the job's stream "
                                              "(it restarted?) before it knew the source's frames")
        out = [TakeOver(self.frames_sent, self.frames_total)]
        self.frames_sent = self.frames_total     # all of them are to be delivered now
        self.heard = now - self.timing.resend_wait
        return out + self._enter_mapping(now)

    def _draining(self, now: float) -> list:
        quiet = min(self.timing.stall_timeout, self.timing.resend_wait)
        if len(self.fused_seqs) + len(self.failed_seqs) + len(self.skipped_seqs) >= self.frames_sent or \
                now - self.heard > quiet:
            return self._enter_mapping(now)
        return []

    def _enter_mapping(self, now: float) -> list:
        self.phase = Phase.MAPPING
        self.last_round = self.progress = now
        self.last_eos = self.last_query = None
        return self._mapping(now)

    def _mapping(self, now: float) -> list:
        out = []
        if self.last_eos is None or now - self.last_eos >= self.timing.eos_interval:
            out.append(self._eos(now))
        self.progress = max(self.progress, self.heard)
        if now - self.progress > self.timing.map_timeout:
            return out + self._end(JobState.FAILED, (
                f"the mapper did not complete the map in time: no progress for {self.timing.map_timeout:g} s "
                f"({self.frames_integrated or 0} of {self.frames_sent} frames integrated; is the mapper up?)"))
        if self.last_query is None or now - self.last_query >= self.timing.map_poll:
            self.last_query = now
            out.append(QueryMap())
        return out

    def _eos(self, now: float) -> PublishEndOfStream:
        self.last_eos = now
        self.eos_skip = self.failed_seqs | self.given_up | self.skipped_seqs
        return PublishEndOfStream(self.frames_sent, tuple(sorted(self.eos_skip)))

    def _maybe_resend(self, missing, now: float) -> list:
        if missing is None:
            return []                            # the mapper has not got the end-of-stream (yet)
        lost = {int(q) for q in missing} - self.failed_seqs - self.given_up - self.skipped_seqs
        if not lost or now - max(self.heard, self.last_round) < self.timing.resend_wait:
            return []
        self.last_round = now
        if self.rounds >= self.timing.resend_rounds:
            self.given_up |= lost
            self.missing_seqs = set(self.given_up)
            return [GiveUp(tuple(sorted(lost)), self.rounds), self._eos(now)]   # the mapper completes without them
        self.rounds += 1
        if not self.any_source_alive:            # nobody to re-send from: the round is spent
            return [Resend((), self.rounds, tuple(sorted(lost)))]
        self.frames_resent += len(lost)
        return [Resend(tuple(sorted(lost)), self.rounds)]

    def _settle(self, frames: int, missing) -> list:
        failed = set(self.failed_seqs)
        named = missing is not None
        lost = (({int(q) for q in missing} if named else set()) | self.given_up) - failed - self.skipped_seqs
        # the verdict counts for itself: every frame sent, less the failed and the skipped ones,
        # must be in the map, whatever the map says it lacks (a mapper that names nothing, or one
        # an end-of-stream announcing fewer frames than were sent completed early)
        expected = self.frames_sent - len(failed) - len(self.skipped_seqs) if not self.live else 0
        unknown = max(0, expected - frames - len(lost))
        self.frames_integrated, self.missing_seqs, self.missing_unknown = frames, lost, unknown
        state, error = delivery_verdict(self.frames_sent or self.frames_total or 0, frames, failed, lost, unknown,
                                        self.frame_error, None if self.live else self.rounds,
                                        unknown_why=EARLY if named else UNNAMED)
        return self._end(state, error)

    def _end(self, state: JobState, error: str | None = None) -> list:
        self.phase = Phase.ENDED
        return [End(state, error)]

    def _with_frame_errors(self, error: str) -> str:
        """A job's error, with the frames fusion could not fuse when there are any (a source that
        stalled because fusion failed every frame says so)."""
        if not self.failed_seqs:
            return error
        return (f"{error} ({len(self.failed_seqs)} frames failed in fusion, seqs {compact_ranges(self.failed_seqs)}; "
                f"first error: {self.frame_error})")


class EndOfStreamRefused(ValueError):
    """A bridge's end-of-stream the delivery does not take (the words say why)."""


UNNAMED = "lost on the way (the mapper does not say which)"
EARLY = ("not integrated, though the map is complete (completed early: an end-of-stream announced fewer frames "
         "than were sent)")


def delivery_verdict(sent: int, integrated: int, failed: set, lost: set, unknown: int, first_error: str | None,
                     rounds: int | None, unknown_why: str = UNNAMED) -> tuple[JobState, str | None]:
    """A job's end state by its complete map, and the error naming what the map lacks:
    ``completed`` when nothing failed and nothing is missing, ``failed`` when no frame was
    integrated, else ``degraded``. ``rounds`` is the re-send rounds tried (None: a live job,
    with no source to re-send from); ``unknown`` frames are missing by the count alone, for the
    reason ``unknown_why`` gives."""
    absent = len(failed) + len(lost) + unknown
    if not absent:
        return JobState.COMPLETED, None
    of = f" of {sent}" if sent else ""
    if rounds is None:
        after = " (a live job has no source to re-send them from)"
    else:
        after = f" after {rounds} re-send round{'s' if rounds != 1 else ''}"
    parts = []
    if failed:
        parts.append(f"{len(failed)} failed in fusion (seqs {compact_ranges(failed)}; first error: {first_error})")
    if lost:
        parts.append(f"{len(lost)} lost on the way and not recovered{after} (seqs {compact_ranges(lost)})")
    if unknown:
        parts.append(f"{unknown} {unknown_why}")
    if integrated == 0:
        if failed and not lost and not unknown:
            return JobState.FAILED, (f"fusion failed every frame ({len(failed)}{of}; seqs {compact_ranges(failed)}): "
                                     f"first error: {first_error}")
        return JobState.FAILED, f"no frame reached the map: {absent}{of} frames are missing: " + "; ".join(parts)
    return JobState.DEGRADED, f"{absent}{of} frames are not in the map: " + "; ".join(parts)

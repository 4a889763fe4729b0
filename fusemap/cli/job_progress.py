"""A job's progress on stderr while ``fusemap job`` waits for it.

On a terminal, one line rewritten in place: a bar of the frames fused out of the source's total,
the rate and the time left at that rate (ETA)::

    job 4f2a9c1e0b7d running: [#########---------------] 15/40 frames fused, 3.1 frames/s, ETA 8 s (6 s)

In a log (stderr not a terminal), the same words without the bar, a line when the job's state
changes and at most every :data:`LOG_INTERVAL` seconds otherwise. A live job has no total until
its end-of-stream: no bar, no ETA.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

from fusemap.api_models import JobDetail, JobState

BAR_WIDTH = 24
LOG_INTERVAL = 5.0           # seconds between lines in a log while the state stays the same


def bar(done: int, total: int, width: int = BAR_WIDTH) -> str:
    """``[####----]``: ``done`` of ``total`` as ``width`` characters."""
    filled = min(width, (width * done) // total) if total > 0 else 0
    return "[" + "#" * filled + "-" * (width - filled) + "]"


def duration(seconds: float) -> str:
    """``8 s``, ``2 min 05 s``, ``1 h 02 min``."""
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


class JobProgress:
    """Shows each :class:`~fusemap.api_models.JobDetail` it is given (``update``, the
    ``on_progress`` of ``Client.wait_for_job``); ``close`` ends a terminal's line. ``tty``
    defaults to whether ``stream`` is a terminal; ``clock`` is for tests."""

    def __init__(self, stream: TextIO | None = None, tty: bool | None = None, interval: float = LOG_INTERVAL,
                 clock: Callable[[], float] = time.monotonic):
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) if tty is None else tty
        self.interval, self.clock = interval, clock
        self.t0 = clock()
        self._first: tuple[float, int] | None = None     # (time, frames fused) when it was first seen running
        self._shown: tuple[JobState, str] | None = None  # the state and the words last shown
        self._shown_at = -float("inf")
        self._open = False                               # a terminal line not yet ended

    def rate(self, job: JobDetail, now: float) -> float | None:
        """Frames fused per second since the job was first seen running (None before any)."""
        if job.state is JobState.RUNNING and self._first is None:
            self._first = (now, job.frames.fused)
        if self._first is None:
            return None
        t, fused = self._first
        return (job.frames.fused - fused) / (now - t) if now > t and job.frames.fused > fused else None

    def words(self, job: JobDetail, now: float) -> str:
        """The line without its elapsed time: state, bar (terminal), frames, rate, ETA."""
        fr = job.frames
        total = fr.total
        line = f"job {job.id} {job.state.value}: "
        done = fr.fused + fr.skipped                     # a skipped frame is done with, as a fused one
        if self.tty and total:
            line += bar(done, total) + " "
        line += f"{fr.fused}/{total if total is not None else '?'} frames fused"
        if fr.skipped:
            line += f", {fr.skipped} skipped" + (f" ({fr.skipped_lag} for lag)" if fr.skipped_lag else "")
        if fr.failed:
            line += f", {fr.failed} failed"
        if fr.resent:
            line += f", {fr.resent} re-sent"
        rate = self.rate(job, now)
        if rate and not job.state.ended:
            line += f", {rate:.1f} frames/s"
            if total:
                line += f", ETA {duration(max(total - done, 0) / rate)}"
        return line

    def update(self, job: JobDetail) -> None:
        now = self.clock()
        words = self.words(job, now)
        changed_state = self._shown is None or self._shown[0] is not job.state
        if self.tty:
            due = self._shown is None or words != self._shown[1] or now - self._shown_at >= 1.0
        else:
            due = changed_state or (words != self._shown[1] and now - self._shown_at >= self.interval)
        if not due:
            return
        line = f"{words} ({duration(now - self.t0)})"
        if self.tty:
            self.stream.write("\r" + line + "\x1b[K")
            self._open = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
        self._shown, self._shown_at = (job.state, words), now

    def close(self) -> None:
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False

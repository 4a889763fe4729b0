"""A robot bridge's side of a live job: what it publishes, and with what authority.

A live job is made with ``POST /jobs {"source": "live", ...}``; the answer's ``bridge_token`` is
the job's alone and is given only there. The bridge (a session logged in as the ``bridge`` role)
publishes the job's frames on ``fusemap/jobs/{job}/frames``, each carrying that token (fusion
fuses no frame of the job without it), and, when it is done, one end-of-stream carrying it on
``fusemap/jobs/{job}/control``. The coordinator alone reads
that key: it takes the end-of-stream only with the job's token and a frame count that covers
every frame already fused, and passes it on to the mapper (docs/security.md). Every put blocks
rather than drops when a queue is full (:func:`fusemap.runtime.bus.publish`).

    bridge = LiveBridge(session, created.id, created.bridge_token)
    for frame in frames:
        bridge.send(frame_message(created.id, frame))
    bridge.end()
"""

from __future__ import annotations

import dataclasses

from fusemap.runtime.bus import publish
from proto import Control, FrameMessage, keys


class LiveBridge:
    """Publishes one live job's frames and its end-of-stream (``session``: a zenoh session
    logged in as ``bridge``; ``job`` and ``bridge_token``: what ``POST /jobs`` answered)."""

    def __init__(self, session, job: str, bridge_token: str):
        self.session, self.job, self.token = session, keys.check_id("job id", job), bridge_token
        self.frames = 0                          # seqs 0 .. frames-1 cover every frame sent so far

    def send(self, frame: FrameMessage) -> None:
        """Publish one frame of the job, with the job's token (fusion fuses no frame of the job
        without it); ValueError for a frame of another job."""
        if frame.job != self.job:
            raise ValueError(f"a frame of job {frame.job!r}, not of {self.job!r}")
        publish(self.session, keys.frames(self.job), dataclasses.replace(frame, token=self.token).encode())
        self.frames = max(self.frames, int(frame.seq) + 1)

    def end(self, frames: int | None = None) -> None:
        """The job's end-of-stream: ``frames`` sent, seqs ``0 .. frames-1`` (default: up to the
        highest seq sent). The map completes once they are integrated, or the mapper's grace time
        after this with those it has."""
        count = self.frames if frames is None else int(frames)
        publish(self.session, keys.control(self.job),
                Control(self.job, "end-of-stream", frames=count, token=self.token).encode())

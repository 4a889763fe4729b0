"""A job: one run of the pipeline over one source, as it is stored, sent on the bus and served.

A source is a synthetic scene (``office:2``), a recorded sequence under the source service's data
root, or ``live`` (a robot bridge publishes the frames). :class:`JobState` is where a job is;
:func:`job_record` and :func:`job_from_record` are the one JSON form of a job (the store's rows,
the coordinator's replies to the API).
"""

from __future__ import annotations

import dataclasses
import enum
import time
from dataclasses import dataclass, field

from fusemap.runtime.seq_ranges import seq_ranges, seqs_of_ranges


class JobState(str, enum.Enum):
    """Where a job is: ``queued``, ``running``, then for good ``completed`` (the map holds every
    frame the source sent), ``degraded`` (the map is complete but lacks some frames, named in the
    job's error), ``failed`` or ``cancelled``."""

    QUEUED = "queued"
    RUNNING = "running"
    COMPLETED = "completed"
    DEGRADED = "degraded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def ended(self) -> bool:
        """Whether a job in this state has ended for good."""
        return self not in (JobState.QUEUED, JobState.RUNNING)

    @property
    def active(self) -> bool:
        """Whether a job in this state counts against the cap of jobs run at once."""
        return not self.ended


ENDED_STATES = tuple(s for s in JobState if s.ended)


class SourceKind(str, enum.Enum):
    """What a job's source is (the ``kind`` of its summary)."""

    SYNTHETIC = "synthetic"
    SEQUENCE = "sequence"
    LIVE = "live"


@dataclass
class Job:
    """A job's record: what it runs, where it is, and its frames along the pipeline."""

    id: str
    source: str
    source_kind: SourceKind
    mode: str
    options: dict
    state: JobState = JobState.QUEUED
    created: float = field(default_factory=time.time)
    started: float | None = None
    finished: float | None = None
    frames_total: int | None = None
    frames_sent: int = 0
    frames_fused: int = 0
    frames_failed: int = 0                      # frames fusion could not fuse (FrameErrors)
    failed_seqs: set = field(default_factory=set)
    frames_skipped: int = 0                     # frames fusion skipped (keyframe policy, a live job's lag bound)
    frames_skipped_lag: int = 0                 # of them, those that waited past the live job's max_lag
    frame_error: str | None = None              # the first FrameError's text ("fusion: ...")
    frames_integrated: int | None = None        # frames in the map, as the mapper last said
    frames_resent: int = 0                      # frames asked again of the source (re-send rounds)
    missing_seqs: set = field(default_factory=set)   # frames the map ended without that did not fail
    missing_unknown: int = 0                    # frames the map ended without, seqs not known (old mapper)
    stage_seconds: dict = field(default_factory=dict)
    late_branches: dict = field(default_factory=dict)
    error: str | None = None
    ground_truth: dict | None = None
    source_instance: str | None = None          # the source-service instance streaming the job
    source_state: str | None = None             # its last proto.SourceStatus state
    token_sha256: str = ""                      # SHA-256 (hex) of the token its frames carry (fusion checks it)
    owners: dict = field(default_factory=dict)  # the fusion and mapper instances that own the job (proto.OWNER_ROLES)
    former_mappers: list = field(default_factory=list)   # mapper instances that owned it before it moved, to be told
                                                          # to drop it when they come back

    @property
    def ended(self) -> bool:
        return self.state.ended


_SEQ_SETS = ("failed_seqs", "missing_seqs")
_FIELDS = [f.name for f in dataclasses.fields(Job)]


def job_record(job: Job, ground_truth: bool = True) -> dict:
    """A job as a JSON object (seq sets as [first, last] runs). ``ground_truth`` False leaves the
    ground truth out (a summary), saying only whether there is one (``has_ground_truth``)."""
    out = {name: getattr(job, name) for name in _FIELDS}
    out["source_kind"], out["state"] = job.source_kind.value, job.state.value
    out["stage_seconds"], out["late_branches"] = dict(job.stage_seconds), dict(job.late_branches)
    out["options"] = dict(job.options)
    out["owners"], out["former_mappers"] = dict(job.owners), list(job.former_mappers)
    for name in _SEQ_SETS:
        out[name] = [list(r) for r in seq_ranges(out[name])]
    out["has_ground_truth"] = job.ground_truth is not None
    if not ground_truth:
        out["ground_truth"] = None
    return out


def job_from_record(record: dict) -> Job:
    """The Job a JSON object holds (fields it does not know are ignored, missing ones take
    defaults; ``has_ground_truth`` without the ground truth keeps an empty one)."""
    values = {k: v for k, v in record.items() if k in _FIELDS}
    values["source_kind"] = SourceKind(values["source_kind"])
    values["state"] = JobState(values.get("state", JobState.QUEUED))
    for name in _SEQ_SETS:
        if name in values:
            values[name] = seqs_of_ranges(values[name])
    if values.get("ground_truth") is None and record.get("has_ground_truth"):
        values["ground_truth"] = {}
    return Job(**values)

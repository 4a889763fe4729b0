"""The job lifecycle in one place: the :class:`Job` record and its :class:`JobState`, the
request checks, the store, the delivery state machine and the coordinator that owns them on the
bus (``services/coordinator``). The API, the CLI and the viewer read jobs through these types."""

from fusemap.jobs.model import Job, JobState, SourceKind, job_from_record, job_record

__all__ = ["Job", "JobState", "SourceKind", "job_from_record", "job_record"]

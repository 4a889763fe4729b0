"""The API's side of the job coordinator: each job request asked on ``fusemap/coordinator/jobs``.

The API runs no job itself (``services/coordinator`` does): it asks the coordinator with a
:class:`proto.JobCommand` and serves the :class:`~fusemap.jobs.model.Job` s it answers. A refusal
comes back as the coordinator's :class:`~fusemap.jobs.errors.RequestError` (the same class, the
same words); no answer at all is :class:`~fusemap.jobs.errors.CoordinatorDown` (503).
"""

from __future__ import annotations

from fusemap.jobs.errors import CoordinatorDown, JobNotFound, error_of_reply
from fusemap.jobs.model import Job, JobState, job_from_record
from fusemap.runtime.bus import payload_bytes
from proto import ErrorReply, JobCommand, JobReply, ProtoError, keys


def known_id(job_id: str) -> str:
    """``job_id`` when it can name a job (one key chunk, :func:`proto.keys.check_id`); anything
    else names no job (JobNotFound), whatever route it came by."""
    try:
        return keys.check_id("job id", job_id)
    except ValueError:
        raise JobNotFound(job_id) from None


class CoordinatorClient:
    """Job requests over the bus; ``timeout`` is how long one may take (a new job's source is
    opened before the coordinator answers)."""

    def __init__(self, session, timeout: float = 40.0):
        self.session, self.timeout = session, timeout

    def ask(self, command: JobCommand, timeout: float | None = None) -> list[Job]:
        """The jobs the coordinator answers ``command`` with (RequestError when it refuses)."""
        return [job_from_record(r) for r in self.records(command, timeout)]

    def records(self, command: JobCommand, timeout: float | None = None) -> list[dict]:
        """The job records the coordinator answers ``command`` with (RequestError when it refuses)."""
        problem = None
        for reply in self.session.get(keys.COORDINATOR_JOBS, payload=command.encode(),
                                      timeout=timeout or self.timeout):
            if reply.ok is not None:
                return JobReply.decode(payload_bytes(reply.ok)).jobs
            try:
                err = ErrorReply.decode(payload_bytes(reply.err))
            except (ProtoError, ValueError):          # zenoh's own: a timeout
                problem = payload_bytes(reply.err).decode("utf-8", "replace")
                continue
            if err.code == "internal":
                raise RuntimeError(err.message)
            raise error_of_reply(err.code, err.field, err.message)
        raise CoordinatorDown() if problem is None else CoordinatorDown(
            f"the job coordinator did not answer in time ({problem}); try again")

    def create(self, source: str, mode: str, options: dict) -> tuple[Job, str]:
        """The new job, and its bridge token ("" unless the job is live: its bridge's end-of-stream
        must carry it; the coordinator gives it in this reply only)."""
        (record,) = self.records(JobCommand("create", source=source, mode=mode, options=options))
        return job_from_record(record), str(record.get("bridge_token", ""))

    def get(self, job_id: str) -> Job:
        return self.ask(JobCommand("get", known_id(job_id)), timeout=min(self.timeout, 5.0))[0]

    def jobs(self, state: JobState | None = None) -> list[Job]:
        """Every job (in ``state``), oldest first, without their ground truths."""
        return self.ask(JobCommand("list", state=state.value if state else ""), timeout=min(self.timeout, 10.0))

    def cancel(self, job_id: str) -> Job:
        return self.ask(JobCommand("cancel", known_id(job_id)), timeout=min(self.timeout, 5.0))[0]

    def delete(self, job_id: str) -> Job:
        return self.ask(JobCommand("delete", known_id(job_id)), timeout=min(self.timeout, 5.0))[0]


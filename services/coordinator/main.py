"""The coordinator service: every job's lifecycle (:class:`fusemap.jobs.coordinator.JobCoordinator`)
behind the queryable ``fusemap/coordinator/jobs``.

The API asks it with :class:`proto.JobCommand` s and serves what it answers (:class:`proto.JobReply`,
the jobs' records, or an :class:`proto.ErrorReply` whose ``code`` names the refusal). Commands are
answered on a thread pool, never on the bus's callback thread: a new job waits for its source to
be opened. One coordinator runs per stack; it owns the jobs' SQLite store.
"""

from __future__ import annotations

import dataclasses
import logging
from concurrent.futures import ThreadPoolExecutor

from fusemap.jobs.coordinator import JobCoordinator
from fusemap.jobs.delivery import Timing
from fusemap.jobs.errors import BadRequest, RequestError
from fusemap.jobs.model import JobState, job_record
from fusemap.runtime.logs import log_event
from fusemap.runtime.service import Service, run_service
from fusemap.runtime.settings import CoordinatorSettings
from proto import ErrorReply, JobCommand, JobReply, ProtoError, keys


class CoordinatorService(Service):
    """The job coordinator on the bus. ``delivery`` replaces waits of the delivery's
    :class:`~fusemap.jobs.delivery.Timing` (``{"resend_wait": 1.0}``) and ``source_wait``,
    ``source_timeout``, ``map_query_timeout``, ``store_timeout`` are the coordinator's own (tests); other keyword
    arguments override the settings (``jobs_state_dir=...``, ``instance="c1"``)."""

    name = "coordinator"
    settings_class = CoordinatorSettings

    def __init__(self, settings: CoordinatorSettings | None = None, bus=None, delivery: dict | None = None,
                 **overrides):
        own = ("source_wait", "source_timeout", "map_query_timeout", "store_timeout")
        coordinator_options = {k: overrides.pop(k) for k in own if k in overrides}
        super().__init__(settings, bus=bus, **overrides)
        s: CoordinatorSettings = self.settings
        timing = dataclasses.replace(Timing(stall_timeout=s.job_stall_timeout, live_idle=s.job_live_idle_timeout,
                                            source_lost=s.job_source_lost),
                                     **(delivery or {}))
        self.coordinator = JobCoordinator(self.session, state_dir=s.jobs_state_dir, window=s.job_window,
                                          timing=timing, max_active_jobs=s.jobs_max_active,
                                          retain_jobs=s.jobs_retain, retain_seconds=s.jobs_retain_seconds,
                                          owner_lost=s.jobs_owner_lost, metrics=self.metrics,
                                          live_fusion={"max_lag": s.live_max_lag,
                                                       "keyframe_translation": s.live_keyframe_translation,
                                                       "keyframe_rotation": s.live_keyframe_rotation,
                                                       "keyframe_interval": s.live_keyframe_interval},
                                          **coordinator_options)
        self.answering = ThreadPoolExecutor(8, thread_name_prefix="commands")
        self.declare(self.session.declare_queryable(keys.COORDINATOR_JOBS, self._on_command))
        self.announce()

    def _on_command(self, query) -> None:
        self.answering.submit(self._answer, query)

    def _answer(self, query) -> None:
        try:
            try:
                command = JobCommand.decode(query.payload.to_bytes() if query.payload is not None else b"")
            except ProtoError as e:
                self.bad_message(str(query.key_expr), e)
                query.reply_err(ErrorReply(str(e), e.field).encode())
                return
            try:
                query.reply(keys.COORDINATOR_JOBS, self.run(command).encode())
                self.metrics.inc("commands_total", action=command.action)
            except RequestError as e:
                query.reply_err(ErrorReply(e.problem, e.field, e.code).encode())
            except Exception as e:          # never let one command stop the coordinator
                log_event(self.log, logging.ERROR, "command failed", action=command.action, error=str(e))
                query.reply_err(ErrorReply(f"the coordinator failed: {e}", "", "internal").encode())
        finally:
            query.drop()

    def run(self, command: JobCommand) -> JobReply:
        """The reply to one command (RequestError when it is refused)."""
        c = self.coordinator
        if command.action == "create":
            job = c.create(command.source, command.mode or "fused+propsel", command.options)
            token = c.bridge_token(job.id)          # a live job's, for its creator only: in no other reply
            return JobReply([{**job_record(job), **({"bridge_token": token} if token else {})}])
        if command.action == "list":
            if command.state and command.state not in {s.value for s in JobState}:
                raise BadRequest("state", f"{command.state!r} is not a job state")
            state = JobState(command.state) if command.state else None
            return JobReply([job_record(j, ground_truth=False) for j in c.jobs(state)])
        action = {"get": c.get, "cancel": c.cancel, "delete": c.delete}[command.action]
        return JobReply([job_record(action(command.job))])

    def update_metrics(self) -> None:
        counts = dict.fromkeys(JobState, 0)
        for j in self.coordinator.jobs():
            counts[j.state] += 1
        for state, n in counts.items():
            self.metrics.set("jobs", n, help="jobs by state", state=state.value)
        for role, instances in self.coordinator.owned().items():
            for instance, jobs in instances.items():
                self.metrics.set("jobs_owned", len(jobs), help="running jobs by owner instance", role=role,
                                 owner=instance)

    def close(self) -> None:
        self.answering.shutdown(wait=False, cancel_futures=True)
        self.coordinator.close()
        super().close()


if __name__ == "__main__":
    run_service(CoordinatorService)

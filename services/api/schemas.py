"""The API's request model (``POST /jobs``), the errors it documents, and how its answers are built.

The response models (the JSON the API answers with) are :mod:`fusemap.api_models`, shared with
:mod:`fusemap.client`; a job's options are :mod:`fusemap.jobs.options`' one schema, which the
coordinator checks jobs with too. This module re-exports both for the routes and builds the
answers from the coordinator's jobs and the mapper's maps (:func:`job_summary`, :func:`object_map`, ...).

Field order is the order of the keys in the JSON. Python names that are not the JSON key carry
it as an alias (``source_kind`` is ``kind``, ``class_`` is ``class``).

Requests are strict: integers are JSON integers (``true`` is not 1), numbers are finite, strings
are strings, and every object refuses keys it does not know. A body that is not JSON, not an
object, or has a field of the wrong JSON type or missing is answered 422; a value of the right
type that is out of range or not one of the allowed ones is answered 400 (``services.api.app``
decides, from the kind of error). Either way the answer is an :class:`ErrorBody` naming the field.
The ranges and choices are in the OpenAPI document, so a client can check before it asks.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
from pydantic import ConfigDict, Field, StrictStr, ValidationError, field_validator

from fusemap.api_models import (  # noqa: F401  (re-exported: the routes' response models)
    ErrorBody, Evaluation, FrameCounts, GroundTruthVerdict, Health, JobCancelled, JobCreated, JobDetail, JobList,
    JobState, JobSummary, MapObjectDetail, MapObjectItem, MapObjectList, Mode, ObjectEvaluation, ObjectMapDocument,
    ObjectMapEntry, ObjectVerdict, Page, Pose, Provenance, Scores, Sighting, SourceKind, Trajectory,
)
from fusemap.jobs.options import (  # noqa: F401  (the one schema of a job's options, shared with the coordinator)
    BAD_VALUE, MODE_HELP, FusionOptions, JobOptions, ModeField, TimeOfDay, _Request, bad_value, json_int, rule,
)
from fusemap.types.classes import top_labels
from fusemap.runtime.seq_ranges import compact_ranges

if TYPE_CHECKING:
    from fusemap.jobs.model import Job
    from services.api.maps import JobMap




# -- errors ---------------------------------------------------------------------------------------
ERROR_DESCRIPTIONS = {
    400: "a value in the request is not allowed (out of range, not one of the choices, unknown key)",
    401: "the request changes state and has no valid `Authorization: Bearer <token>`",
    403: "a sequence path outside the data root",
    404: "no such job, sequence or route",
    405: "the path does not take this method",
    409: "the job cannot do this in its state, or its source has no ground truth",
    413: "the request body is larger than FUSEMAP_API_MAX_BODY_BYTES",
    422: "the body is not JSON (malformed, nested too deeply, not UTF-8), not an object, or a field is missing "
         "or of the wrong type; or the sequence at the path cannot be read",
    429: "FUSEMAP_JOBS_MAX_ACTIVE jobs are already queued or running; try again after Retry-After seconds",
    500: "a failure inside the API (logged under the answer's id)",
    503: "no map to give: the mapper has none for the job, no mapper is up, or the mapper is busy and no "
         "earlier map of the job is kept (then with Retry-After)",
}
RETRY_AFTER = {"Retry-After": {"description": "seconds after which trying again may succeed",
                               "schema": {"type": "integer", "minimum": 0}}}
HEADERS = {429: RETRY_AFTER, 503: RETRY_AFTER}       # the headers an error status may carry


JOBS_UNAVAILABLE = ("no job coordinator is up, or its job store cannot be written (nothing was changed); try again "
                    "after Retry-After seconds")


def error_responses(*statuses: int, descriptions: dict[int, str] | None = None) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for error statuses, all answered with :class:`ErrorBody`
    (``descriptions``: this operation's words for some of them)."""
    words = {**ERROR_DESCRIPTIONS, **(descriptions or {})}
    return {s: {"model": ErrorBody, "description": words[s], **({"headers": HEADERS[s]} if s in HEADERS else {})}
            for s in statuses}


# -- job requests ---------------------------------------------------------------------------------
SOURCE_FORBIDDEN = re.compile(r"[\x00-\x1f\x7f]")
NAME_MAX = 255                         # bytes in one path component (Linux's NAME_MAX)
SOURCE_MAX = 4096                      # characters in a source (Linux's PATH_MAX)


class JobRequest(_Request):
    """``POST /jobs``: what to map, how."""

    model_config = ConfigDict(json_schema_extra={"examples": [
        {"source": "office:5", "mode": "fused+propsel", "options": {"frames": 40, "size": "320x240", "time": "day"}},
        {"source": "live", "mode": "fused+propsel", "options": {"fusion": {"unconfirmed": "drop"}}},
    ]})

    source: Annotated[StrictStr, Field(min_length=1, max_length=SOURCE_MAX, pattern=r"^[^\x00-\x1f\x7f]+$")] = Field(
        description="a synthetic scene (office:2), a sequence path under the data root, or 'live'",
        examples=["office:5", "live", "recordings/kitchen"])
    mode: ModeField = Field(Mode("fused+propsel"), description=MODE_HELP)
    options: JobOptions = Field(default_factory=JobOptions, description="source options and fusion settings")

    @field_validator("source", mode="wrap")
    @classmethod
    def _source_is_a_name(cls, source, handler):
        try:
            source = handler(source)
        except ValidationError as e:
            if not isinstance(source, str) or any(err["type"].endswith("_type") for err in e.errors()):
                raise
            checked = None
        else:
            checked = source
        try:
            parts = [p.encode("utf-8") for p in source.split("/")]
        except UnicodeEncodeError:
            raise bad_value("must be valid UTF-8 text") from None
        if checked is None or SOURCE_FORBIDDEN.search(source):
            raise bad_value(f"must be 1 to {SOURCE_MAX} characters with no control characters: "
                            "a scene name (office:2), a sequence path under the data root, or 'live'")
        if any(len(p) > NAME_MAX for p in parts):
            raise bad_value(f"a path part is longer than {NAME_MAX} bytes")
        return source


# -- building the answers ---------------------------------------------------------------------------
# The response models are fusemap.api_models (shared with fusemap.client); these build them from
# the coordinator's jobs and the mapper's maps.
def frame_counts(job: "Job") -> FrameCounts:
    """A job's frames along the pipeline, as ``GET /jobs/{id}`` gives them."""
    return FrameCounts(total=job.frames_total, sent=job.frames_sent, fused=job.frames_fused, failed=job.frames_failed,
                       skipped=job.frames_skipped, skipped_lag=job.frames_skipped_lag, integrated=job.frames_integrated, resent=job.frames_resent,
                       missing=len(job.missing_seqs) + job.missing_unknown, failed_seqs=compact_ranges(job.failed_seqs),
                       missing_seqs=compact_ranges(job.missing_seqs))


def job_summary(job: "Job", model: type[JobSummary] = JobSummary, **extra) -> JobSummary:
    """A job as the job list gives it (``model`` JobDetail, with its ``extra`` fields, for one job)."""
    fused = max(job.frames_fused, 1)
    return model(id=job.id, source=job.source, source_kind=job.source_kind, mode=job.mode, options=job.options,
                 state=job.state, created=job.created, started=job.started, finished=job.finished,
                 frames=frame_counts(job),
                 stage_seconds_per_frame={k: v / fused for k, v in sorted(job.stage_seconds.items())},
                 late_branches=dict(job.late_branches), error=job.error,
                 has_ground_truth=job.ground_truth is not None, owners=dict(job.owners), **extra)


def job_detail(job: "Job", workers: dict[str, int]) -> JobDetail:
    """One job, with the live workers of each kind."""
    return job_summary(job, JobDetail, workers=workers)


def page_bounds(total: int, offset: int, limit: int) -> dict[str, Any]:
    """The :class:`~fusemap.api_models.Page` fields of the page at ``offset`` of a list of ``total``."""
    end = min(offset + limit, total)
    return {"total": total, "offset": offset, "limit": limit, "next_offset": end if end < total else None}


def object_map(m: "JobMap") -> ObjectMapDocument:
    """A job's map as BenchBot's ``object_map`` document, with how far it has got."""
    return ObjectMapDocument(**m.objects.object_map(), complete=m.complete, frames=m.frames, stale=m.stale)


def map_object_list(m: "JobMap", rows, offset: int = 0, limit: int | None = None) -> MapObjectList:
    """The objects of ``m`` at the indices ``rows`` (the page ``offset``, ``limit`` of them)."""
    return MapObjectList.model_validate(map_object_content(m, rows, offset, limit))


def map_object_content(m: "JobMap", rows, offset: int = 0, limit: int | None = None) -> dict[str, Any]:
    """What :func:`map_object_list` holds as JSON-ready builtins, keys in the model's order and by
    alias: the same document the model gives (``model_dump(by_alias=True)``), made from the map's
    arrays a column at a time instead of a model per object."""
    rows = np.asarray(rows if isinstance(rows, np.ndarray) else list(rows), np.int64).reshape(-1)
    total = len(rows)
    page = rows[offset:] if limit is None else rows[offset:offset + limit]
    o = m.objects
    labels = top_labels(o.probs[page], o.class_list) if len(page) else np.zeros(0, np.int64)
    names = [o.class_list[k] for k in labels.tolist()]
    probs = o.probs[page].astype(np.float64)
    probability = probs[np.arange(len(page)), labels].tolist()
    objects = [{"id": i, "class": name, "probability": p, "centroid": c, "extent": e, "observations": n,
                "first_seq": first, "last_seq": last, "label_probs": dist}
               for i, name, p, c, e, n, first, last, dist in zip(
                   o.ids[page].tolist(), names, probability, o.centroids[page].tolist(), o.extents[page].tolist(),
                   o.observations[page].tolist(), o.first_seq[page].tolist(), o.last_seq[page].tolist(),
                   probs.tolist())]
    end = offset + len(objects)
    return {"objects": objects, "count": len(objects), "complete": bool(m.complete), "total": total,
            "offset": offset, "next_offset": end if end < total else None, "stale": bool(m.stale)}

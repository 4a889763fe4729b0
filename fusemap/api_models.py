"""The REST API's response models: the JSON it answers with, field by field, in one place.

The API (``services/api``) declares its routes' answers with these models and builds them from
its jobs and maps (``services.api.schemas``); :mod:`fusemap.client` reads the answers back into
them. Both sides share this one definition, so a client is typed with the server's own models.

Field order is the order of the keys in the JSON. Python names that are not the JSON key carry
it as an alias (``source_kind`` is ``kind``, ``class_`` is ``class``); a model reads either, and
``model_dump(by_alias=True)`` gives the JSON's keys. The models need only pydantic and the job
vocabulary (:mod:`fusemap.jobs.model`), nothing of the server.
"""

from __future__ import annotations

import enum
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from fusemap.jobs.model import JobState, SourceKind
from fusemap.perception.modes import MODES
from fusemap.runtime.seq_ranges import RANGES_SHOWN

__all__ = [
    "ErrorBody", "Evaluation", "FrameCounts", "GroundTruthVerdict", "Health", "JobCancelled",
    "JobCreated", "JobDetail", "JobList", "JobState", "JobSummary", "MapObjectDetail", "MapObjectItem",
    "MapObjectList", "Mode", "ObjectEvaluation", "ObjectMapDocument", "ObjectMapEntry", "ObjectVerdict", "Page", "Pose",
    "Provenance", "Scores", "Sighting", "SourceKind", "Trajectory",
]


def strip_null_defaults(schema: dict[str, Any]) -> None:
    """Optional fields have no default in the document ("absent" is the default)."""
    for prop in schema.get("properties", {}).values():
        if prop.get("default", 0) is None:
            del prop["default"]


class _Model(BaseModel):
    model_config = ConfigDict(populate_by_name=True)


Mode = enum.Enum("Mode", {m: m for m in MODES}, type=str, module=__name__)
Mode.__doc__ = "A pipeline mode (README: pipeline modes)."

STALE_HELP = ("true when the mapper (alive, but busy) did not answer in time and this is the last map it gave "
              "for the job; ask again for a fresh one")


# -- errors ---------------------------------------------------------------------------------------
class ErrorBody(_Model):
    """Every answer that is not a success (4xx, 500, 503): the problem and the request field it
    is about (``""`` when it is about no one field). A 500 also carries ``id``, the key of the
    server's log line about it."""

    model_config = ConfigDict(json_schema_extra=strip_null_defaults)

    error: str = Field(description="what is wrong, for a person")
    field: str = Field(description="the request field at fault: a body path (options.frames), a query "
                                   "parameter (region), job, source, authorization, path, method, body, or ''")
    id: str = Field(None, description="only in a 500: the id the server logged the failure under")


# -- jobs -----------------------------------------------------------------------------------------
class JobCreated(_Model):
    id: str
    state: JobState
    url: str = Field(description="the job's path (under the prefix the request used)")
    bridge_token: str | None = Field(
        None, description="a live job's bridge token, given in this answer only: the bridge's end-of-stream "
                          "control must carry it (docs/architecture.md, 'Live robots'); null for other jobs")


class JobCancelled(_Model):
    id: str
    state: str = Field(description="'cancelling' while a running job stops, else its state",
                       json_schema_extra={"enum": ["cancelling", *(s.value for s in JobState)]})


class FrameCounts(_Model):
    """A job's frames along the pipeline. ``sent - fused - failed - skipped`` are still in flight
    (or were lost before fusion); a job that ended ``completed`` has every sent frame integrated
    but the skipped ones."""

    total: int | None = Field(description="frames in the source (null for live until end-of-stream)")
    sent: int = Field(description="frames the source published (re-sent ones not counted again)")
    fused: int = Field(description="distinct frames fusion published fused detections for")
    failed: int = Field(0, description="frames fusion could not fuse (each announced by a FrameError)")
    skipped: int = Field(0, description="frames fusion did not map: no keyframe (the camera had not moved or turned "
                                        "enough since the last frame mapped) or, of a live job, waited past its "
                                        "max_lag (skipped_lag of them); a completed job has every other sent frame "
                                        "integrated")
    skipped_lag: int = Field(0, description="of the skipped frames, those a live job skipped because they waited "
                                            "past its options.fusion.max_lag (fusion could not keep up with the camera)")
    integrated: int | None = Field(None, description="frames in the map, as the mapper last said (null until "
                                                     "the API has asked it)")
    resent: int = Field(0, description="frames asked again of the source because the map lacked them "
                                       "(a restarted mapper or router lost them)")
    missing: int = Field(0, description="frames the map ended without that did not fail in fusion (lost, and "
                                        "not recovered by the re-sends); with failed, what a degraded job lacks")
    failed_seqs: str = Field("", description=f"the failed frames' seqs as compact ranges (\"3-5, 9\"), at most "
                                             f"{RANGES_SHOWN} ranges, the rest counted")
    missing_seqs: str = Field("", description="the missing frames' seqs, the same way")


class JobSummary(_Model):
    id: str
    source: str
    source_kind: SourceKind = Field(alias="kind")
    mode: Mode
    options: dict[str, Any] = Field(description="the options as given (JobOptions)")
    state: JobState
    created: float = Field(description="Unix time, seconds")
    started: float | None
    finished: float | None
    frames: FrameCounts
    stage_seconds_per_frame: dict[str, float]
    late_branches: dict[str, int]
    error: str | None
    has_ground_truth: bool
    owners: dict[str, str] = Field({}, description="the fusion and mapper instances that own the job (its frames "
                                                   "go to that fusion, its map is that mapper's)")


class JobDetail(JobSummary):
    workers: dict[str, int] = Field(description="live workers of each kind")


class Page(_Model):
    """Where a page is in the whole list."""

    total: int = Field(description="items in the whole list (after the filters)")
    offset: int = Field(description="index of this page's first item in the whole list")
    limit: int = Field(description="most items a page holds")
    next_offset: int | None = Field(description="the offset of the next page; null on the last page")


class JobList(Page):
    jobs: list[JobSummary] = Field(description="the jobs of this page, oldest first")


# -- maps -----------------------------------------------------------------------------------------
class ObjectMapEntry(_Model):
    label_probs: list[float] = Field(description="a distribution over class_list")
    centroid: list[float] = Field(description="x, y, z in the map frame, metres")
    extent: list[float] = Field(description="full dx, dy, dz, metres")


class ObjectMapDocument(_Model):
    """The BenchBot ``object_map`` results document, and how far the map has got."""

    objects: list[ObjectMapEntry]
    class_list: list[str]
    complete: bool
    frames: int
    stale: bool = Field(False, description=STALE_HELP)


class MapObjectItem(_Model):
    """One object of a job's map."""

    id: int
    class_: str = Field(alias="class", description="the most probable class other than background")
    probability: float = Field(description="the probability of that class")
    centroid: list[float] = Field(description="x, y, z in the map frame, metres")
    extent: list[float] = Field(description="full dx, dy, dz, metres")
    observations: int
    first_seq: int
    last_seq: int
    label_probs: list[float] = Field(description="a distribution over the map's class list")


class MapObjectList(_Model):
    """A page of a map's objects (those the filters keep), with how many there are in all."""

    objects: list[MapObjectItem]
    count: int = Field(description="objects on this page")
    complete: bool
    total: int = Field(None, description="objects the filters keep, on every page")
    offset: int = Field(0, description="index of this page's first object among them")
    next_offset: int | None = Field(None, description="the offset of the next page; null on the last page")
    stale: bool = Field(False, description=STALE_HELP)


class Sighting(_Model):
    seq: int = Field(description="the frame")
    branch: Literal["2d", "3d", "both"] | None = Field(description="the branch whose detection it was "
                                                                   "(null: not known)")


class Provenance(_Model):
    """Where a map object came from."""

    frames: list[int] = Field(description="the distinct frames of its latest observations (at most 100)")
    sightings: list[Sighting] = Field(description="each of those observations, with its branch")
    branch_counts: dict[str, int] = Field(description="all its observations, by branch (2d, 3d, both)")


class MapObjectDetail(MapObjectItem):
    """One map object with where it came from, and how far the map has got."""

    provenance: Provenance | None = Field(description="null when the mapper keeps none for it")
    complete: bool
    frames: int = Field(description="frames in the map")


class Pose(_Model):
    seq: int
    position: list[float] = Field(description="the camera's x, y, z in the map frame, metres")
    T_map_cam: list[list[float]] = Field(description="the 4x4 pose, camera to map")


class Trajectory(_Model):
    """The camera pose of every frame the mapper integrated with one (the latest 5000), by seq."""

    job: str
    poses: list[Pose]
    count: int
    frames: int = Field(description="frames in the map")
    complete: bool


class Scores(_Model):
    """OMQ and its parts, BenchBot's names (``fusemap.eval.omq``)."""

    OMQ: float
    avg_pairwise: float
    avg_label: float
    avg_spatial: float
    avg_fp_quality: float
    TP: int
    FP: int
    FN: int


class Evaluation(Scores):
    """OMQ and its parts (BenchBot's names) of the job's map against its ground truth."""

    complete: bool
    frames: int
    stale: bool = Field(False, description=STALE_HELP)


class GroundTruthVerdict(_Model):
    """A ground-truth object, matched by a map object or missed."""

    index: int = Field(description="its index in the ground truth")
    id: str | int | None = None
    class_: str | None = Field(alias="class")
    centroid: list[float]
    extent: list[float]
    status: Literal["matched", "missed"]
    object_id: int | None = Field(None, description="the map object paired with it (null: missed)")


class ObjectVerdict(_Model):
    """A map object: ``matched`` (with its qualities), ``false_positive`` (with its cost) or
    ``group`` (absorbed by a group ground truth)."""

    model_config = ConfigDict(populate_by_name=True, json_schema_extra=strip_null_defaults)

    id: int
    status: Literal["matched", "false_positive", "group"]
    gt_index: int = Field(None, description="matched: the ground-truth object's index")
    pairwise: float = Field(None, description="matched: the pair's quality")
    label: float = Field(None, description="matched: its label quality")
    spatial: float = Field(None, description="matched: its spatial quality")
    cost: float = Field(None, description="false_positive: what it costs avg_fp_quality")


class ObjectEvaluation(Scores):
    """The evaluation object by object, with the scores of :class:`Evaluation`."""

    ground_truth: list[GroundTruthVerdict]
    objects: list[ObjectVerdict]
    complete: bool
    frames: int = Field(description="frames in the map")


# -- the system -----------------------------------------------------------------------------------
class Health(_Model):
    """Who is alive, by liveliness token (a busy service is present, a dead one is not)."""

    status: Literal["ok", "degraded"]
    services: dict[str, list[str]] = Field(description="live instances of each service (those holding a liveliness token)")
    workers: dict[str, int] = Field(description="live workers of each kind")
    missing: list[str] = Field(description="core services and worker kinds with no live instance")
    restarts: dict[str, dict[str, int]] | None = Field(
        None, description="restarts of each process by service, then replica, from the stack supervisor "
                          "(`fusemap up`), asked for 0.5 s at most; null when no supervisor is alive or "
                          "none answered in time")
    owners: dict[str, dict[str, list[str]]] | None = Field(
        None, description="which fusion and mapper instance owns which running job: service, then instance, "
                          "then the ids of the running jobs it owns; every live instance is listed ([] when it "
                          "owns none), and an instance no longer alive while it still owns a running job "
                          "(lost: its jobs are handed over after FUSEMAP_JOBS_OWNER_LOST seconds). From the "
                          "coordinator, asked for 0.5 s at most; null when it is not alive or did not answer "
                          "in time")

"""A job's map: the BenchBot object map, the objects with filters, the evaluation."""

from __future__ import annotations

import json
import re
from typing import Annotated, Callable

import numpy as np
from fastapi import APIRouter, Depends, Query
from fastapi.responses import Response

from fusemap.eval import evaluate
from fusemap.types import MapObjects, canonical_class
from services.api.deps import JobsDep, MapsDep
from services.api.errors import BadRequest, NoGroundTruth
from services.api.routes.jobs import JobId
from services.api.schemas import Evaluation, MapObjectList, ObjectMapDocument, error_responses, map_object_content, object_map

router = APIRouter(prefix="/jobs/{job_id}", tags=["maps"])
MAP_ERRORS = error_responses(404, 503)
_NUMBER = r"\s*[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?\s*"
REGION_PATTERN = f"^{_NUMBER}(?:,{_NUMBER}){{5}}$"       # six numbers, comma-separated


@router.get("/map", response_model=ObjectMapDocument, operation_id="get_map",
            summary="The map (BenchBot object_map)", responses=MAP_ERRORS)
def get_map(job_id: JobId, jobs: JobsDep, maps: MapsDep) -> ObjectMapDocument:
    """The job's map as BenchBot's ``object_map`` results document, with ``complete``, ``frames``
    (how many frames it holds) and ``stale`` (true: the mapper is up but busy, and this is the last
    map it gave). 503 when the mapper has no map for the job, when no mapper is up, or when the
    mapper is busy and no earlier map is kept (with ``Retry-After``)."""
    job = jobs.get(job_id)
    return object_map(maps.map(job_id, owner=job.owners.get("mapper")))


def parse_class(name: str | None) -> str | None:
    """The canonical class a ``class=`` filter names; BadRequest for an unknown one."""
    if name is None:
        return None
    want = canonical_class(name)
    if want is None:
        raise BadRequest("class", f"unknown class {name!r}")
    return want


def parse_region(region: str | None) -> np.ndarray | None:
    """The box ``x0,y0,z0,x1,y1,z1`` of a ``region=`` filter; BadRequest for a malformed one."""
    if region is None:
        return None
    try:
        box = [float(v) for v in region.split(",")] if re.fullmatch(REGION_PATTERN, region) else []
    except ValueError:
        box = []
    if len(box) != 6 or not all(np.isfinite(box)) or any(box[i] > box[i + 3] for i in range(3)):
        raise BadRequest("region", "must be six finite numbers x0,y0,z0,x1,y1,z1 with x0<=x1, y0<=y1, z0<=z1")
    return np.array(box, np.float64)


def select(objects: MapObjects, want: str | None, box: np.ndarray | None, min_probability: float) -> np.ndarray:
    """Indices of the objects of class ``want`` (any class when None) whose class has at least
    ``min_probability`` and whose centroid is inside ``box``."""
    keep = np.ones(len(objects), bool)
    if want is not None:
        keep &= np.array(objects.label_names, dtype=object) == want
    if min_probability > 0:
        keep &= objects.label_probabilities.astype(np.float64) >= min_probability
    if box is not None:
        keep &= np.all((box[:3] <= objects.centroids) & (objects.centroids <= box[3:]), axis=1)
    return np.flatnonzero(keep)


def object_filter(class_: Annotated[str | None, Query(alias="class", max_length=256,
                                                      description="class name or synonym", examples=["chair"])] = None,
                  region: Annotated[str | None, Query(max_length=1024, examples=["-2,-2,0,2,2,1.5"],
                                                      json_schema_extra={"pattern": REGION_PATTERN},
                                                      description="x0,y0,z0,x1,y1,z1: objects whose centroid is inside")] = None,
                  min_probability: Annotated[float, Query(ge=0.0, le=1.0, allow_inf_nan=False,
                                                          description="objects whose class has at least this probability")] = 0.0):
    """The map-object filters every route that lists objects takes (``class``, ``region``,
    ``min_probability``, together or alone): a function of the map giving the chosen indices."""
    return Selection(parse_class(class_), parse_region(region), min_probability)


class Selection:
    """The filters of a request, parsed: called with a map's objects it gives the chosen indices;
    ``key`` tells requests that choose alike apart from the others."""

    def __init__(self, want: str | None, box: np.ndarray | None, min_probability: float):
        self.want, self.box, self.min_probability = want, box, float(min_probability)
        self.key = (want, None if box is None else tuple(box.tolist()), self.min_probability)

    def __call__(self, objects: MapObjects) -> np.ndarray:
        return select(objects, self.want, self.box, self.min_probability)


ObjectFilter = Annotated[Callable[[MapObjects], np.ndarray], Depends(object_filter)]


BODIES_KEPT = 32                                         # response bodies kept per map (JobMap.bodies)


def json_body(content) -> bytes:
    """JSON as the app's JSONResponse writes it (json.dumps, compact, UTF-8)."""
    return json.dumps(content, ensure_ascii=False, allow_nan=False, indent=None, separators=(",", ":")).encode("utf-8")


@router.get("/map/objects", response_model=MapObjectList, operation_id="list_objects",
            summary="The map's objects, filtered",
            responses=error_responses(400, 404, 503))
def get_objects(job_id: JobId, jobs: JobsDep, maps: MapsDep, chosen: ObjectFilter,
                offset: Annotated[int, Query(ge=0, le=10**9, description="objects to skip")] = 0,
                limit: Annotated[int, Query(ge=1, le=10000, description="most objects to return")] = 10000) -> Response:
    """The map's objects, each with its class, the probability of that class, its cuboid, how
    often and from which frame to which it was seen, and its distribution; filtered (``class``,
    ``region``, ``min_probability``, together or alone) and a page at a time."""
    # The body is the MapObjectList document, written from the map's arrays (map_object_content)
    # rather than validated model by model, and kept with the map (the map reader gives the same
    # JobMap while the mapper's snapshot is unchanged) for the next request that asks alike.
    job = jobs.get(job_id)
    m = maps.map(job_id, owner=job.owners.get("mapper"))
    key = (chosen.key, offset, limit) if isinstance(chosen, Selection) else None
    body = m.bodies.get(key) if key is not None else None
    if body is None:
        body = json_body(map_object_content(m, chosen(m.objects), offset=offset, limit=limit))
        if key is not None:
            if len(m.bodies) >= BODIES_KEPT:
                m.bodies.clear()
            m.bodies[key] = body
    return Response(body, media_type="application/json")


@router.get("/evaluation", response_model=Evaluation, operation_id="get_evaluation",
            summary="OMQ against the ground truth",
            responses=error_responses(404, 409, 503))
def evaluation(job_id: JobId, jobs: JobsDep, maps: MapsDep) -> Evaluation:
    """OMQ and its parts of the map against the ground truth of the job's source (409 when it has
    none: a live job, or a sequence recorded without one)."""
    job = jobs.get(job_id)
    if job.ground_truth is None:
        raise NoGroundTruth()
    m = maps.map(job_id, owner=job.owners.get("mapper"))
    scores = evaluate(m.objects.object_map(), job.ground_truth).scores()
    return Evaluation(**scores, complete=m.complete, frames=m.frames, stale=m.stale)

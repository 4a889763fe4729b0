"""The API's operations as plain descriptions of a request and of its answer, shared by the sync
and the async client: each function here says what to send (method, path, query, body) and how to
read the answer (:func:`decode`); the clients only send it.

Paths are the versioned ones (``/v1/...``) under the client's base URL, so a base URL with a path
of its own (a reverse proxy's prefix) keeps it.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal
from urllib.parse import quote

import httpx
from pydantic import BaseModel, ValidationError

from fusemap.api_models import (
    Evaluation, Health, JobCancelled, JobCreated, JobDetail, JobList, JobState, MapObjectDetail, MapObjectList,
    ObjectEvaluation, ObjectMapDocument, Trajectory,
)
from fusemap.client.errors import UnexpectedAnswer, error_from

PREFIX = "/v1"
OPENMETRICS = "application/openmetrics-text; version=1.0.0"

Region = str | Sequence[float]


@dataclass(frozen=True)
class Call:
    """One request and how its answer is read: ``answer`` is ``model`` (JSON into the model),
    ``bytes``, ``text`` or ``none``; ``also`` are error statuses whose body is still the model (a
    degraded ``/health`` is a 503 with a Health body)."""

    method: str
    path: str
    params: dict[str, Any] | None = None
    body: Any = None
    headers: dict[str, str] | None = None
    answer: Literal["model", "bytes", "text", "none"] = "model"
    model: type[BaseModel] | None = None
    also: tuple[int, ...] = ()

    def request_args(self) -> dict[str, Any]:
        """The keyword arguments of ``httpx.Client.request`` for this call."""
        args: dict[str, Any] = {"params": self.params, "headers": self.headers}
        if self.body is not None:
            args["json"] = self.body
        return args


def decode(call: Call, response: httpx.Response):
    """The answer ``call`` reads from ``response``; the ApiError of an error status."""
    status = response.status_code
    if status >= 400 and status not in call.also:
        raise error_from(response)
    if call.answer == "none":
        return None
    if call.answer == "bytes":
        return response.content
    if call.answer == "text":
        return response.text
    try:
        return call.model.model_validate_json(response.content)
    except (ValidationError, json.JSONDecodeError, UnicodeDecodeError) as e:
        if status >= 400:                  # an error status whose body is not the model after all
            raise error_from(response) from None
        raise UnexpectedAnswer(status, response.text, f"not a {call.model.__name__}: {str(e).splitlines()[0]}") from None


def _job(job_id: str, tail: str = "") -> str:
    return f"{PREFIX}/jobs/{quote(job_id, safe='')}{tail}"


def region_param(region: Region | None) -> str | None:
    """A ``region=`` filter: ``x0,y0,z0,x1,y1,z1`` as given, or from six numbers."""
    if region is None or isinstance(region, str):
        return region
    box = [float(v) for v in region]
    if len(box) != 6:
        raise ValueError(f"a region is six numbers x0, y0, z0, x1, y1, z1; got {len(box)}")
    return ",".join(repr(v) for v in box)


def object_filters(class_: str | None = None, region: Region | None = None,
                   min_probability: float | None = None) -> dict[str, Any]:
    """The query of the routes that choose map objects (only the filters given)."""
    params = {"class": class_, "region": region_param(region), "min_probability": min_probability}
    return {k: v for k, v in params.items() if v is not None}


# -- the operations, by the OpenAPI document's operation ids --------------------------------------
def create_job(source: str, mode: str | None = None, options: dict[str, Any] | None = None) -> Call:
    body: dict[str, Any] = {"source": source}
    if mode is not None:
        body["mode"] = str(getattr(mode, "value", mode))
    if options:
        body["options"] = options
    return Call("POST", f"{PREFIX}/jobs", body=body, model=JobCreated)


def list_jobs(state: JobState | str | None = None, offset: int = 0, limit: int | None = None) -> Call:
    params = {"state": None if state is None else str(getattr(state, "value", state)), "offset": offset or None,
              "limit": limit}
    return Call("GET", f"{PREFIX}/jobs", params={k: v for k, v in params.items() if v is not None}, model=JobList)


def get_job(job_id: str) -> Call:
    return Call("GET", _job(job_id), model=JobDetail)


def cancel_job(job_id: str) -> Call:
    return Call("POST", _job(job_id, "/cancel"), model=JobCancelled)


def delete_job(job_id: str) -> Call:
    return Call("DELETE", _job(job_id), answer="none")


def get_map(job_id: str) -> Call:
    return Call("GET", _job(job_id, "/map"), model=ObjectMapDocument)


def list_objects(job_id: str, class_: str | None = None, region: Region | None = None,
                 min_probability: float | None = None, offset: int = 0, limit: int | None = None) -> Call:
    params = object_filters(class_, region, min_probability)
    params.update({k: v for k, v in (("offset", offset or None), ("limit", limit)) if v is not None})
    return Call("GET", _job(job_id, "/map/objects"), params=params, model=MapObjectList)


def get_object(job_id: str, object_id: int) -> Call:
    return Call("GET", _job(job_id, f"/map/objects/{int(object_id)}"), model=MapObjectDetail)


def get_evaluation(job_id: str) -> Call:
    return Call("GET", _job(job_id, "/evaluation"), model=Evaluation)


def get_evaluation_objects(job_id: str) -> Call:
    return Call("GET", _job(job_id, "/evaluation/objects"), model=ObjectEvaluation)


def get_trajectory(job_id: str) -> Call:
    return Call("GET", _job(job_id, "/trajectory"), model=Trajectory)


def map_export(job_id: str, kind: Literal["ply", "glb"], class_: str | None = None, region: Region | None = None,
               min_probability: float | None = None) -> Call:
    return Call("GET", _job(job_id, f"/map.{kind}"), params=object_filters(class_, region, min_probability),
                answer="bytes")


def map_events(job_id: str) -> Call:
    return Call("GET", _job(job_id, "/map/events"), headers={"Accept": "text/event-stream"}, answer="none")


def health() -> Call:
    return Call("GET", f"{PREFIX}/health", model=Health, also=(503,))


def metrics(openmetrics: bool = False) -> Call:
    return Call("GET", f"{PREFIX}/metrics", headers={"Accept": OPENMETRICS} if openmetrics else None, answer="text")

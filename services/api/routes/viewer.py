"""The map viewer: a page that draws a job's map in 3D (``/viewer``), its static files, and the
data it needs beyond the map routes: one object with where it came from, the camera trajectory,
the evaluation object by object, and the map's live updates as server-sent events.

Every path is relative to this router, so the routes work under any prefix the app gives them;
the page finds the API from its own URL (a ``<base>`` written from the request's path).

    GET /                                       a landing page linking the viewer and the API docs
    GET /viewer                                 the page (``?job=ID`` opens a job)
    GET /viewer/static/{path}                   its script, style and vendored three.js
    GET /jobs/{id}/map/objects/{object_id}      one object, with its provenance (frames, branches)
    GET /jobs/{id}/trajectory                   the camera poses of the frames the mapper integrated
    GET /jobs/{id}/evaluation/objects           ground truth matched or missed, objects matched or
                                                false positives (409 without ground truth)
    GET /jobs/{id}/map/events                   text/event-stream: snapshot, update, progress, end
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, StreamingResponse
from starlette.concurrency import run_in_threadpool

from fusemap.runtime.bus import payload_bytes
from fusemap.runtime.wire import map_objects, provenance_of
from fusemap.types import CLASS_LIST
from proto import MapSnapshot, MapUpdate, ProtoError, keys
from services.api.deps import JobsDep, MapsDep, SessionDep
from services.api.errors import MapUnavailable, NoGroundTruth
from fusemap.eval import evaluate
from fusemap.jobs.model import ENDED_STATES
from fusemap.viz.palette import class_hex
from services.api.schemas import MapObjectDetail, ObjectEvaluation, Trajectory, error_responses

router = APIRouter(tags=["viewer"])

VIEWER_DIR = Path(__file__).resolve().parent.parent / "viewer"
MEDIA_TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html", ".png": "image/png",
               ".svg": "image/svg+xml", ".txt": "text/plain", ".md": "text/markdown"}
STREAM_SECONDS = 20.0        # a stream ends after this long and the browser reconnects (so the API can stop)
PROGRESS_SECONDS = 1.0       # how often a stream reports the job's progress
QUEUE_LIMIT = 256            # updates a slow client may lag behind before it is sent a fresh snapshot


# -- the page ---------------------------------------------------------------------------------------
def _base(request: Request, suffix: str) -> str:
    """The API's base path (with a trailing slash) from the path of a request to ``suffix``."""
    path = request.url.path
    path = path[: -len(suffix)] if path.endswith(suffix) else path.rstrip("/").rsplit("/", 1)[0]
    return (path.rstrip("/") + "/").replace('"', "")


@router.get("/", response_class=HTMLResponse, include_in_schema=False)
def index(request: Request) -> HTMLResponse:
    base = _base(request, "/")
    return HTMLResponse(f"""<!doctype html><html lang="en"><head><meta charset="utf-8"><title>FuseMap</title>
<base href="{base}"><link rel="stylesheet" href="viewer/static/viewer.css"></head>
<body class="landing"><main><h1>FuseMap</h1><p>Semantic object maps from RGB-D frames.</p>
<ul><li><a href="viewer">Map viewer</a>: the jobs and their maps in 3D, live while a job runs</li>
<li><a href="docs">API documentation</a> (OpenAPI)</li><li><a href="jobs">Jobs</a> (JSON)</li>
<li><a href="health">Health</a></li></ul></main></body></html>""")


def class_colours() -> list[list[str]]:
    """[class, "#rrggbb"] in the class list's order: the palette of FuseMap's pictures and exports."""
    return [[name, class_hex(name)] for name in CLASS_LIST]


@router.get("/viewer", response_class=HTMLResponse, include_in_schema=False)
def viewer_page(request: Request) -> HTMLResponse:
    html = (VIEWER_DIR / "index.html").read_text(encoding="utf-8")
    html = html.replace("{{BASE}}", _base(request, "/viewer")).replace(
        "{{CLASSES}}", json.dumps(class_colours()).replace("<", "\\u003c")).replace(
        "{{ENDED_STATES}}", json.dumps([s.value for s in ENDED_STATES]))
    return HTMLResponse(html, headers={"Cache-Control": "no-cache"})


@router.api_route("/viewer/static/{path:path}", methods=["GET", "HEAD"], include_in_schema=False)
def viewer_file(path: str):
    root = VIEWER_DIR.resolve()
    file = (root / path).resolve()
    if root not in file.parents or not file.is_file() or file.suffix not in MEDIA_TYPES:
        return JSONResponse({"error": f"no viewer file {path!r}", "field": "path"}, status_code=404)
    cache = "public, max-age=86400" if "vendor" in file.relative_to(root).parts else "no-cache"
    return FileResponse(file, media_type=MEDIA_TYPES[file.suffix], headers={"Cache-Control": cache})


# -- the data -----------------------------------------------------------------------------------
# What the OpenAPI document shows of each answer: its model and an example.
_POSE = {"seq": 7, "position": [0.52, -1.9, 1.2],
         "T_map_cam": [[0.0, 0.0, 1.0, 0.52], [-1.0, 0.0, 0.0, -1.9], [0.0, -1.0, 0.0, 1.2], [0.0, 0.0, 0.0, 1.0]]}
OBJECT_EXAMPLE = {"id": 3, "class": "chair", "probability": 0.81, "centroid": [0.5, -1.25, 0.45],
                  "extent": [0.5, 0.55, 0.9], "observations": 3, "first_seq": 2, "last_seq": 7,
                  "label_probs": [0.01, 0.81, 0.18],
                  "provenance": {"frames": [2, 5, 7], "sightings": [{"seq": 2, "branch": "2d"}, {"seq": 5, "branch": "both"},
                                                                    {"seq": 7, "branch": "both"}],
                                 "branch_counts": {"2d": 1, "3d": 0, "both": 2}},
                  "complete": False, "frames": 8}
TRAJECTORY_EXAMPLE = {"job": "4f2a9c1e0b7d", "poses": [_POSE], "count": 1, "frames": 8, "complete": False}
EVALUATION_OBJECTS_EXAMPLE = {
    "OMQ": 0.53, "avg_pairwise": 0.61, "avg_label": 0.78, "avg_spatial": 0.48, "avg_fp_quality": 0.9,
    "TP": 1, "FP": 1, "FN": 1,
    "ground_truth": [{"index": 0, "id": "chair_0", "class": "chair", "centroid": [0.5, -1.2, 0.45],
                      "extent": [0.55, 0.55, 0.9], "status": "matched", "object_id": 3},
                     {"index": 1, "id": "cup_0", "class": "cup", "centroid": [1.1, 0.2, 0.8],
                      "extent": [0.08, 0.08, 0.1], "status": "missed", "object_id": None}],
    "objects": [{"id": 3, "status": "matched", "gt_index": 0, "pairwise": 0.61, "label": 0.78, "spatial": 0.48},
                {"id": 9, "status": "false_positive", "cost": 0.1}],
    "complete": True, "frames": 40}
EVENTS_EXAMPLE = (
    "retry: 1000\n\n"
    "event: snapshot\ndata: {\"objects\":[],\"trajectory\":[],\"frames\":0,\"complete\":false,\"available\":true}\n\n"
    "event: progress\ndata: {\"id\":\"4f2a9c1e0b7d\",\"state\":\"running\",\"error\":null,"
    "\"frames\":{\"total\":40,\"sent\":2,\"fused\":1}}\n\n"
    "event: update\ndata: {\"seq\":0,\"changed\":[...],\"removed\":[],\"pose\":{\"seq\":0,...}}\n\n"
    "event: end\ndata: {\"state\":\"completed\"}\n\n")


def json_answer(model, description: str, example: dict) -> dict:
    """An OpenAPI 200 answer: JSON of ``model``, with an example."""
    return {"model": model, "description": description, "content": {"application/json": {"example": example}}}



def objects_json(objects) -> list[dict]:
    """Map objects (messages) as ``/map/objects`` lists them, each with its ``provenance``."""
    m = map_objects(MapSnapshot("viewer", list(objects)))
    names, probability = m.label_names, m.label_probabilities
    return [{"id": int(m.ids[i]), "class": names[i], "probability": float(probability[i]),
             "centroid": [float(x) for x in m.centroids[i]], "extent": [float(x) for x in m.extents[i]],
             "observations": int(m.observations[i]), "first_seq": int(m.first_seq[i]), "last_seq": int(m.last_seq[i]),
             "label_probs": [float(x) for x in m.probs[i]], "provenance": provenance_of(o)}
            for i, o in enumerate(objects)]


def trajectory_json(snap: MapSnapshot) -> list[dict]:
    if snap.trajectory is None:
        return []
    return [{"seq": int(q), "position": [float(x) for x in T[:3, 3]], "T_map_cam": T.tolist()}
            for q, T in zip(snap.trajectory_seqs, snap.trajectory)]


def pose_json(seq: int, T) -> dict | None:
    if T is None:
        return None
    return {"seq": int(seq), "position": [float(x) for x in T[:3, 3]], "T_map_cam": np.asarray(T).tolist()}


def progress_json(job) -> dict:
    return {"id": job.id, "state": job.state, "error": job.error,
            "frames": {"total": job.frames_total, "sent": job.frames_sent, "fused": job.frames_fused}}


@router.get("/jobs/{job_id}/map/objects/{object_id}", tags=["viewer"], operation_id="get_object",
            summary="One map object, with its provenance",
            responses={200: json_answer(MapObjectDetail, "the object, where it came from, and how far the map has got",
                                        OBJECT_EXAMPLE), **error_responses(404, 503)})
def get_object(job_id: str, object_id: int, jobs: JobsDep, maps: MapsDep):
    """One map object with ``provenance``: ``frames`` (the latest frames that observed it, at most
    100), ``sightings`` (each with the branch that saw it: ``2d``, ``3d`` or ``both``) and
    ``branch_counts`` over all its observations."""
    job = jobs.get(job_id)
    snap = maps.snapshot(job_id, "provenance", owner=job.owners.get("mapper"))
    for o in snap.objects:
        if o.id == object_id:
            return {**objects_json([o])[0], "complete": snap.complete, "frames": snap.frames}
    return JSONResponse({"error": f"no object {object_id} in job {job_id}'s map", "field": "object"}, status_code=404)


@router.get("/jobs/{job_id}/trajectory", tags=["viewer"], operation_id="get_trajectory",
            summary="The camera's poses",
            responses={200: json_answer(Trajectory, "the pose of every frame the mapper integrated with one",
                                        TRAJECTORY_EXAMPLE), **error_responses(404, 503)})
def get_trajectory(job_id: str, jobs: JobsDep, maps: MapsDep):
    """The camera pose (``T_map_cam``, and its ``position``) of every frame the mapper integrated
    with one (the latest 5000), by seq."""
    job = jobs.get(job_id)
    snap = maps.snapshot(job_id, "trajectory", owner=job.owners.get("mapper"))
    poses = trajectory_json(snap)
    return {"job": job_id, "poses": poses, "count": len(poses), "frames": snap.frames, "complete": snap.complete}


@router.get("/jobs/{job_id}/evaluation/objects", tags=["viewer"], operation_id="get_evaluation_objects",
            summary="The evaluation object by object",
            responses={200: json_answer(ObjectEvaluation, "the scores, each ground-truth object matched or missed, "
                                        "each map object matched, a false positive or in a group",
                                        EVALUATION_OBJECTS_EXAMPLE), **error_responses(404, 409, 503)})
def evaluation_objects(job_id: str, jobs: JobsDep, maps: MapsDep):
    """The evaluation object by object: each ground-truth object ``matched`` (with the map object
    it is paired with) or ``missed``; each map object ``matched`` (with its qualities),
    ``false_positive`` (with its cost) or ``group`` (absorbed by a group ground truth)."""
    job = jobs.get(job_id)
    if job.ground_truth is None:
        raise NoGroundTruth()
    m = maps.map(job_id, owner=job.owners.get("mapper"))
    r = evaluate(m.objects.object_map(), job.ground_truth)
    ids = [int(i) for i in m.objects.ids]
    pair_of_gt = {p.gt_index: p for p in r.pairs}
    pair_of_prop = {p.proposal_index: p for p in r.pairs}
    gt = []
    for g, o in enumerate(job.ground_truth.get("objects", [])):
        p = pair_of_gt.get(g)
        gt.append({"index": g, "id": o.get("id"), "class": o.get("class"), "centroid": [float(x) for x in o["centroid"]],
                   "extent": [float(x) for x in o["extent"]], "status": "matched" if p else "missed",
                   "object_id": ids[p.proposal_index] if p else None})
    fp_cost = dict(zip(r.false_positives, r.fp_costs))
    objects = []
    for i, oid in enumerate(ids):
        p = pair_of_prop.get(i)
        if p is not None:
            objects.append({"id": oid, "status": "matched", "gt_index": p.gt_index, "pairwise": p.pairwise,
                            "label": p.label, "spatial": p.spatial})
        elif i in fp_cost:
            objects.append({"id": oid, "status": "false_positive", "cost": fp_cost[i]})
        else:
            objects.append({"id": oid, "status": "group"})
    return {**r.scores(), "ground_truth": gt, "objects": objects, "complete": m.complete, "frames": m.frames}


# -- live updates -------------------------------------------------------------------------------
def sse(event: str, data) -> str:
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


@router.get("/jobs/{job_id}/map/events", tags=["viewer"], operation_id="map_events", response_class=StreamingResponse,
            summary="The map's live updates (server-sent events)",
            responses={200: {"description": "server-sent events: snapshot, then update, progress and end",
                             "content": {"text/event-stream": {"schema": {"type": "string"},
                                                               "example": EVENTS_EXAMPLE}}},
                       **error_responses(404)})
async def map_events(job_id: str, jobs: JobsDep, maps: MapsDep, session: SessionDep):
    """Server-sent events of a job's map, fed by the mapper's ``map/updates``: first ``snapshot``
    (objects with provenance, trajectory), then ``update`` per change (``seq``, ``changed``
    objects, ``removed`` ids, the frame's ``pose``), ``progress`` every second, and ``end`` when the
    job has ended. A stream lasts at most 20 s; the browser's EventSource reconnects by itself."""
    job = jobs.get(job_id)
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue = asyncio.Queue()
    overflow = {"lost": False}

    def put(payload: bytes) -> None:
        if queue.qsize() >= QUEUE_LIMIT:
            overflow["lost"] = True
        else:
            queue.put_nowait(payload)

    def on_update(sample) -> None:           # a zenoh thread
        try:
            loop.call_soon_threadsafe(put, payload_bytes(sample))
        except RuntimeError:                 # the loop has closed
            pass

    subscriber = session.declare_subscriber(keys.map_updates(job_id), on_update)

    async def snapshot_event() -> str:
        try:
            snap = await run_in_threadpool(maps.snapshot, job_id, "provenance", "trajectory")
        except MapUnavailable:
            return sse("snapshot", {"objects": [], "trajectory": [], "frames": 0, "complete": False, "available": False})
        return sse("snapshot", {"objects": objects_json(snap.objects),
                                "trajectory": trajectory_json(snap), "frames": snap.frames,
                                "complete": snap.complete, "available": True})

    async def stream():
        current = job
        try:
            yield "retry: 1000\n\n"
            yield await snapshot_event()
            yield sse("progress", progress_json(current))
            started = last_progress = time.monotonic()
            while True:
                try:
                    payload = await asyncio.wait_for(queue.get(), timeout=PROGRESS_SECONDS)
                except (asyncio.TimeoutError, TimeoutError):
                    payload = None
                if overflow["lost"]:         # too far behind: start again from the map as it is
                    overflow["lost"] = False
                    while not queue.empty():
                        queue.get_nowait()
                    yield await snapshot_event()
                elif payload is not None:
                    try:
                        u = MapUpdate.decode(payload)
                    except (ProtoError, ValueError):
                        continue
                    yield sse("update", {"seq": u.seq, "changed": objects_json(u.changed), "removed": u.removed,
                                         "pose": pose_json(u.seq, u.T_map_cam)})
                now = time.monotonic()
                if now - last_progress >= PROGRESS_SECONDS:
                    last_progress = now
                    current = await run_in_threadpool(jobs.get, job_id)   # where the coordinator has it now
                    yield sse("progress", progress_json(current))
                if current.ended and queue.empty():
                    yield sse("progress", progress_json(current))
                    yield sse("end", {"state": current.state})
                    return
                if now - started > STREAM_SECONDS:
                    return
        finally:
            subscriber.undeclare()

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

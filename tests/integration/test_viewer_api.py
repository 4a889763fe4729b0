"""The viewer's routes on uvicorn with a real mapper on a real router: the page and its vendored
scripts (nothing from a CDN, every URL relative so the page works under a prefix), one object
with its provenance, the camera trajectory, the evaluation object by object, and the map's live
updates as server-sent events."""

from __future__ import annotations

import asyncio
import json
import math
import re
import time

import httpx
import numpy as np
import pytest
from fastapi import FastAPI

from fusemap.mapping import MapperSettings
from fusemap.mapping.object_map import sharpen
from fusemap.runtime.bus import BusConfig, wait_for
from fusemap.types.classes import BACKGROUND, CLASS_IDS, CLASS_LIST
from fusemap.runtime.bridge import LiveBridge
from proto import FusedDetections, keys
from services.api.app import create_app
from services.api.routes import viewer
from services.mapper.main import MapperService
from tests.conftest import coordinating, serving

C = len(CLASS_LIST)
# class, centroid, extent, provenance
OBJECTS = [("chair", (0.0, 0.0, 0.45), (0.5, 0.5, 0.9), "both"), ("table", (2.0, 0.0, 0.4), (1.2, 0.8, 0.8), "3d"),
           ("cup", (4.0, 0.0, 0.8), (0.1, 0.1, 0.12), "2d")]


def pose(seq):
    T = np.eye(4)
    T[:3, 3] = [0.5 * seq, -2.0, 1.2]
    return T


def fused(job, seq, rows=OBJECTS):
    p = np.full((len(rows), C), 0.2 / (C - 1), np.float32)
    for i, r in enumerate(rows):
        p[i, CLASS_IDS[r[0]]] = 0.8
    p /= p.sum(axis=1, keepdims=True)
    return FusedDetections(job, seq, float(seq), "fused+propsel", np.array([r[1] for r in rows]),
                           np.array([r[2] for r in rows]), p, np.full(len(rows), 0.9, np.float32),
                           [r[3] for r in rows], T_map_cam=pose(seq)).encode()


@pytest.fixture
def served(router, bus, tmp_path):
    mapper = MapperService(state_dir=tmp_path / "state", mapper_grace=5, bus=BusConfig(mode="client", connect=[router]),
                           instance="m1")
    app = create_app(bus=BusConfig(mode="client", connect=[router]), data_root=tmp_path / "data")
    with coordinating(BusConfig(mode="client", connect=[router])) as coordinator, serving(app, join_timeout=30) as url:
        with httpx.Client(base_url=url, timeout=20) as client:
            yield client, coordinator.coordinator, bus()
    mapper.close()


TOKENS: dict[str, str] = {}          # the bridge token of each live job made here


def live_job(client, session, frames=3):
    created = client.post("/jobs", json={"source": "live"}).json()
    job = created["id"]
    TOKENS[job] = created["bridge_token"]
    for seq in range(frames):
        session.put(keys.fused(job), fused(job, seq))
    assert wait_for(lambda: client.get(f"/jobs/{job}/map").status_code == 200
                    and client.get(f"/jobs/{job}/map").json()["frames"] == frames, 10)
    return job


def test_the_page_and_its_scripts_come_from_the_api_alone(served):
    client, _, _ = served
    home = client.get("/")
    assert home.status_code == 200 and 'href="viewer"' in home.text
    page = client.get("/viewer")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert '<base href="/">' in page.text
    urls = re.findall(r'(?:src|href)="([^"]+)"', page.text) + re.findall(r'"\./[^"]+"', page.text)
    assert urls and not [u for u in urls if "//" in u], urls                  # relative: nothing from a CDN
    classes = json.loads(re.search(r"window.FUSEMAP_CLASSES = (.*?);</script>", page.text).group(1))
    assert [c[0] for c in classes] == list(CLASS_LIST) and all(re.fullmatch(r"#[0-9a-f]{6}", c[1]) for c in classes)
    ended = json.loads(re.search(r"window.FUSEMAP_ENDED_STATES = (.*?);</script>", page.text).group(1))
    assert ended == ["completed", "degraded", "failed", "cancelled"]              # the API's JobState, served
    script = client.get("/viewer/static/viewer.js")
    assert script.status_code == 200 and script.headers["content-type"].startswith("text/javascript")
    imports = re.findall(r"^import .* from '([^']+)';", script.text, re.M)
    assert imports == ["three", "three/addons/OrbitControls.js", "three/addons/CSS2DRenderer.js"]
    for name in ("three.module.min.js", "three.core.min.js", "OrbitControls.js", "CSS2DRenderer.js"):
        r = client.get(f"/viewer/static/vendor/{name}")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/javascript") and len(r.content) > 5000
        assert not re.search(r"""from\s*['"]https?:""", r.text)               # no remote module
    assert "MIT License" in client.get("/viewer/static/vendor/LICENSE-three.txt").text
    assert "0.185.1" in client.get("/viewer/static/vendor/README.md").text
    assert client.get("/viewer/static/viewer.css").headers["content-type"].startswith("text/css")
    for bad in ("../routes/viewer.py", "..%2Froutes%2Fviewer.py", "vendor/nothing.js", "index.htm"):
        assert client.get(f"/viewer/static/{bad}").status_code == 404


def test_the_routes_work_under_a_prefix():
    app = FastAPI()
    app.include_router(viewer.router, prefix="/v1")

    async def fetch():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://api") as c:
            return [await c.get(p) for p in ("/v1/viewer", "/v1/viewer/static/viewer.js", "/v1/")]

    page, script, home = asyncio.run(fetch())
    assert page.status_code == 200 and '<base href="/v1/">' in page.text
    assert script.status_code == 200 and '<base href="/v1/">' in home.text


def test_an_object_with_where_it_came_from_and_the_trajectory(served):
    client, _, session = served
    job = live_job(client, session)
    objects = client.get(f"/jobs/{job}/map/objects").json()["objects"]
    assert {o["class"] for o in objects} == {"chair", "table", "cup"}
    for o in objects:
        one = client.get(f"/jobs/{job}/map/objects/{o['id']}").json()
        branch = next(r[3] for r in OBJECTS if r[0] == o["class"])
        assert {k: one[k] for k in o} == o                                    # the /map/objects fields, unchanged
        assert one["provenance"] == {"frames": [0, 1, 2], "sightings": [{"seq": q, "branch": branch} for q in range(3)],
                                     "branch_counts": {b: (3 if b == branch else 0) for b in ("2d", "3d", "both")}}
    missing = client.get(f"/jobs/{job}/map/objects/999")
    assert missing.status_code == 404 and missing.json()["field"] == "object"
    assert client.get(f"/jobs/nope/map/objects/1").status_code == 404
    bad = client.get(f"/jobs/{job}/map/objects/chair")                       # not an object id
    assert 400 <= bad.status_code < 500 and bad.json()["error"]
    traj = client.get(f"/jobs/{job}/trajectory").json()
    assert traj["count"] == 3 and [p["seq"] for p in traj["poses"]] == [0, 1, 2]
    assert traj["poses"][2]["position"] == [1.0, -2.0, 1.2] and np.allclose(traj["poses"][1]["T_map_cam"], pose(1))
    assert client.get("/jobs/nope/trajectory").status_code == 404


def test_the_evaluation_object_by_object(served):
    client, coordinator, session = served
    job = live_job(client, session)
    assert client.get(f"/jobs/{job}/evaluation/objects").status_code == 409    # a live source has no ground truth
    coordinator.get(job).ground_truth = {
        "class_list": list(CLASS_LIST[:-1]),
        "objects": [{"class": "chair", "id": 1, "centroid": [0.0, 0.0, 0.45], "extent": [0.5, 0.5, 0.9]},
                    {"class": "bed", "id": 2, "centroid": [-4.0, 3.0, 0.3], "extent": [2.0, 1.5, 0.6]}]}
    ev = client.get(f"/jobs/{job}/evaluation/objects").json()
    scores = client.get(f"/jobs/{job}/evaluation").json()
    assert {k: ev[k] for k in ("OMQ", "TP", "FP", "FN")} == {k: scores[k] for k in ("OMQ", "TP", "FP", "FN")}
    listed = client.get(f"/jobs/{job}/map/objects").json()["objects"]
    by_class = {o["class"]: o["id"] for o in listed}
    reported = {o["class"]: o["probability"] for o in listed}
    assert [(g["class"], g["status"], g["object_id"]) for g in ev["ground_truth"]] == [
        ("chair", "matched", by_class["chair"]), ("bed", "missed", None)]
    status = {o["id"]: o for o in ev["objects"]}
    assert status[by_class["chair"]]["status"] == "matched" and status[by_class["chair"]]["gt_index"] == 0
    assert status[by_class["chair"]]["spatial"] > 0.9 and status[by_class["chair"]]["label"] == pytest.approx(reported["chair"], abs=1e-4)
    # the detections' 0.8, sharpened as the map reports classes, times the chair's existence (3 hits at 0.9)
    s = MapperSettings()
    e = 1.0 / (1.0 + math.exp(-(math.log(s.prior / (1 - s.prior)) + 3 * 0.9 * s.hit_log_odds)))
    row = np.full(C, 0.2 / (C - 1))
    row[CLASS_IDS["chair"]] = 0.8
    assert reported["chair"] == pytest.approx(sharpen(row, s.label_sharpness, CLASS_IDS[BACKGROUND])[CLASS_IDS["chair"]] * e, abs=1e-4)
    assert {status[by_class[c]]["status"] for c in ("table", "cup")} == {"false_positive"}
    assert (ev["TP"], ev["FP"], ev["FN"]) == (1, 2, 1)


def read_events(lines, until: str, limit: float = 30.0):
    """Server-sent events (event, data) from a stream's lines, up to the first ``until``."""
    events, event, end = [], None, time.monotonic() + limit
    for line in lines:
        if line.startswith("event: "):
            event = line[7:]
        elif line.startswith("data: "):
            events.append((event, json.loads(line[6:])))
            if event == until:
                return events
        if time.monotonic() > end:
            break
    raise AssertionError(f"no {until!r} event: {[e for e, _ in events]}")


def test_live_updates_stream_as_server_sent_events(served):
    client, _, session = served
    job = live_job(client, session, frames=2)
    with client.stream("GET", f"/jobs/{job}/map/events") as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        lines = r.iter_lines()
        first = []
        for line in lines:                                     # the snapshot, then the job's progress
            first.append(line)
            if line.startswith("event: progress"):
                break
        snap = json.loads(next(ln for ln in first if ln.startswith("data: {\"objects\"")).removeprefix("data: "))
        assert len(snap["objects"]) == 3 and [p["seq"] for p in snap["trajectory"]] == [0, 1]
        assert all(o["provenance"]["branch_counts"] for o in snap["objects"])
        session.put(keys.fused(job), fused(job, 2))
        LiveBridge(session, job, TOKENS[job]).end(3)
        events = read_events(lines, "end")
    kinds = [e for e, _ in events]
    assert "update" in kinds and kinds[-1] == "end" and events[-1][1] == {"state": "completed"}
    updates = [d for e, d in events if e == "update"]
    frame2 = next(u for u in updates if u["pose"] and u["pose"]["seq"] == 2)
    assert frame2["pose"]["position"] == [1.0, -2.0, 1.2] and len(frame2["changed"]) == 3 and frame2["removed"] == []
    assert all(o["provenance"]["frames"] == [0, 1, 2] for o in frame2["changed"])
    progress = [d for e, d in events if e == "progress"]
    assert progress[-1]["state"] == "completed" and progress[-1]["frames"]["fused"] == 3
    final = client.get(f"/jobs/{job}/map/objects").json()
    assert final["complete"] and {o["id"] for o in updates[-1]["changed"]} == {o["id"] for o in final["objects"]}
    assert client.get("/jobs/nope/map/events").status_code == 404

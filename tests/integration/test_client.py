"""``fusemap.client`` against the real API served by uvicorn, over real HTTP, on a real router with
the real coordinator, source and mapper services; fusion is played by :class:`SceneFusion`, which
answers every frame with the scene's own ground-truth objects at the frame's camera pose (the
detectors are tests/stack's).

Each answer is read into the API's response models and checked against the JSON the API sent
(the models lose nothing), and each error status comes back as its exception; a server that is
not the API gives UnexpectedAnswer and ServerError, an address with nobody ApiUnreachable."""

from __future__ import annotations

import asyncio
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from types import SimpleNamespace

import httpx
import numpy as np
import pytest

from fusemap.api_models import FrameCounts, JobDetail, JobState, MapObjectList
from fusemap.client import (
    ApiError, ApiUnreachable, AsyncClient, BadRequest, Client, Conflict, Forbidden, JobTimeout, NotFound, ServerError,
    TooManyJobs, Unauthorized, Unavailable, UnexpectedAnswer,
)
from fusemap.eval import evaluate
from fusemap.runtime.bus import BusConfig, open_session, payload_bytes, publish
from fusemap.sim.world import World
from fusemap.types import CLASS_LIST
from proto import FrameMessage, FusedDetections, keys
from services.api.app import create_app
from services.coordinator.main import CoordinatorService
from services.mapper.main import MapperService
from services.source.main import SourceService
from tests.conftest import free_port, serving
from tests.waiting import wait_until
from tests.owners import OwnerKey

TOKEN = "s3cret"
SCENE = "miniroom:1"
FRAMES = 5
JOB = {"source": SCENE, "mode": "3d", "options": {"frames": FRAMES, "size": "64x48", "time": "day"}}
GT = World.build(SCENE, 0, "day").ground_truth()["objects"]
P_TRUE = 0.7                       # the probability SceneFusion gives each object's own class


def scene_detections(job: str, seq: int, T_map_cam) -> bytes:
    """Fused detections of every ground-truth object of the scene, each of its class at P_TRUE."""
    p = np.full((len(GT), len(CLASS_LIST)), (1 - P_TRUE) / (len(CLASS_LIST) - 1), np.float32)
    for i, o in enumerate(GT):
        p[i, CLASS_LIST.index(o["class"])] = P_TRUE
    return FusedDetections(job, seq, float(seq), "3d", np.array([o["centroid"] for o in GT]),
                           np.array([o["extent"] for o in GT]), p, np.full(len(GT), 0.9, np.float32),
                           ["both"] * len(GT), timings={"fuse": 0.01}, T_map_cam=T_map_cam).encode()


class SceneFusion:
    """Plays the fusion service: every frame on the bus is answered with :func:`scene_detections`."""

    def __init__(self, bus: BusConfig):
        self.session = open_session(bus)
        self.sub = self.session.declare_subscriber(keys.ALL_JOB_FRAMES, self._on_frame)
        self.owner_key = OwnerKey(self.session)        # the coordinator hands it every job

    def _on_frame(self, sample) -> None:
        msg = FrameMessage.decode(payload_bytes(sample))
        publish(self.session, keys.fused(msg.job), scene_detections(msg.job, msg.seq, msg.T_map_cam))

    def close(self) -> None:
        self.sub.undeclare()
        self.owner_key.close()
        self.session.close()


@pytest.fixture
def stack(bus_config, tmp_path):
    """The API (``stack.url``) with the coordinator (at most two jobs at once), a source service, a
    mapper (``stack.mapper``) and SceneFusion behind it; the API's token is TOKEN."""
    data = tmp_path / "data"
    data.mkdir()
    source = SourceService(bus=bus_config, data_root=data, instance="src1")
    mapper = MapperService(bus=bus_config, state_dir=tmp_path / "mapper", mapper_grace=5, instance="m1")
    coordinator = CoordinatorService(bus=bus_config, jobs_state_dir=tmp_path / "jobs", jobs_max_active=2,
                                     instance="c1")
    fusion = SceneFusion(bus_config)
    try:
        with serving(create_app(bus=bus_config, data_root=data, token=TOKEN)) as url:
            yield SimpleNamespace(url=url, mapper=mapper)
    finally:
        fusion.close()
        coordinator.close()
        mapper.close()
        source.close()


@pytest.fixture
def api_url(stack) -> str:
    return stack.url


@pytest.fixture
def api(api_url):
    with Client(api_url, token=TOKEN, timeout=60) as client:
        yield client


@pytest.fixture
def raw(api_url):
    """Plain httpx on the same API: what the client reads, as the API sent it."""
    with httpx.Client(base_url=api_url, timeout=60) as client:
        yield client


@pytest.fixture
def done(api):
    """A completed job of the scene (its id)."""
    job = api.create_job(JOB["source"], JOB["mode"], JOB["options"])
    assert api.wait_for_job(job.id, timeout=120).state is JobState.COMPLETED
    return job.id


def as_sent(model) -> dict:
    return model.model_dump(mode="json", by_alias=True, exclude_unset=True)


def test_a_job_from_creation_to_its_end(api, raw):
    created = api.create_job(JOB["source"], JOB["mode"], JOB["options"])
    assert created.url == f"/v1/jobs/{created.id}" and created.state in (JobState.QUEUED, JobState.RUNNING)
    seen: list[JobDetail] = []
    job = api.wait_for_job(created.id, timeout=120, poll=0.05, on_progress=seen.append)
    assert job.state is JobState.COMPLETED and job.error is None and job.source_kind.value == "synthetic"
    assert job.frames == FrameCounts(total=FRAMES, sent=FRAMES, fused=FRAMES, failed=0, integrated=FRAMES, resent=0,
                                     missing=0, failed_seqs="", missing_seqs="")
    assert seen[-1] == job and all(not j.state.ended for j in seen[:-1])
    fused = [j.frames.fused for j in seen]
    assert fused == sorted(fused)                                  # progress only goes forward
    assert job.has_ground_truth and job.mode.value == "3d" and job.options == JOB["options"]
    assert as_sent(api.get_job(created.id)) == {**raw.get(f"/v1/jobs/{created.id}").json(), "workers": job.workers}


def test_jobs_come_a_page_at_a_time(api, raw, done):
    second = api.create_job(JOB["source"], JOB["mode"], {**JOB["options"], "seed": 1}).id
    api.wait_for_job(second, timeout=120)
    first_page = api.list_jobs(limit=1)
    assert (first_page.total, first_page.offset, first_page.limit, first_page.next_offset) == (2, 0, 1, 1)
    assert [j.id for j in first_page.jobs] == [done]
    assert [j.id for j in api.iter_jobs(page=1)] == [done, second]
    assert [j.id for j in api.iter_jobs(state="completed")] == [done, second]
    assert list(api.iter_jobs(state=JobState.FAILED)) == []
    assert as_sent(api.list_jobs()) == raw.get("/v1/jobs").json()


def test_the_map_and_its_objects(api, raw, done):
    m = api.get_map(done)
    assert (m.complete, m.frames, m.stale, len(m.objects)) == (True, FRAMES, False, len(GT))
    assert as_sent(m) == raw.get(f"/v1/jobs/{done}/map").json()
    objects = api.list_objects(done)
    assert isinstance(objects, MapObjectList) and objects.count == objects.total == len(GT)
    assert sorted(o.class_ for o in objects.objects) == sorted(o["class"] for o in GT)
    assert {(o.observations, o.first_seq, o.last_seq) for o in objects.objects} == {(FRAMES, 0, FRAMES - 1)}
    assert as_sent(objects) == raw.get(f"/v1/jobs/{done}/map/objects").json()
    books = api.list_objects(done, class_="book")
    assert [o.class_ for o in books.objects] == ["book", "book"]
    bed = next(o for o in GT if o["class"] == "bed")
    around_bed = [c - 0.1 for c in bed["centroid"]] + [c + 0.1 for c in bed["centroid"]]
    assert [o.class_ for o in api.list_objects(done, region=around_bed).objects] == ["bed"]
    ps = sorted(o.probability for o in objects.objects)
    assert api.list_objects(done, min_probability=ps[-1] + 1e-6).objects == []
    assert [o.id for o in api.list_objects(done, min_probability=ps[6]).objects] == \
        [o.id for o in objects.objects if o.probability >= ps[6]]
    page = api.list_objects(done, offset=10, limit=5)
    assert (page.count, page.offset, page.next_offset) == (len(GT) - 10, 10, None)
    assert [o.id for o in api.iter_objects(done, page=5)] == [o.id for o in objects.objects]


def test_one_object_with_its_provenance_and_the_trajectory(api, raw, done):
    first = api.list_objects(done).objects[0]
    one = api.get_object(done, first.id)
    assert (one.id, one.class_, one.complete, one.frames) == (first.id, first.class_, True, FRAMES)
    assert one.provenance.frames == list(range(FRAMES))
    assert one.provenance.branch_counts == {"2d": 0, "3d": 0, "both": FRAMES}
    assert as_sent(one) == raw.get(f"/v1/jobs/{done}/map/objects/{first.id}").json()
    path = api.trajectory(done)
    assert (path.job, path.count, path.frames, path.complete) == (done, FRAMES, FRAMES, True)
    poses = World.build(SCENE, 0, "day").trajectory(FRAMES)[0]
    assert [p.seq for p in path.poses] == list(range(FRAMES))
    assert np.allclose([p.T_map_cam for p in path.poses], poses)
    assert as_sent(path) == raw.get(f"/v1/jobs/{done}/trajectory").json()


def test_the_evaluation_and_its_objects(api, raw, done):
    scores = api.get_evaluation(done)
    assert (scores.TP, scores.FP, scores.FN, scores.complete, scores.frames) == (len(GT), 0, 0, True, FRAMES)
    here = evaluate(api.get_map(done).model_dump(mode="json"), World.build(SCENE, 0, "day").ground_truth()).scores()
    assert scores.model_dump(include=set(here)) == here                 # the client's map scores the same here
    assert as_sent(scores) == raw.get(f"/v1/jobs/{done}/evaluation").json()
    verdicts = api.get_evaluation_objects(done)
    assert {g.status for g in verdicts.ground_truth} == {"matched"} and len(verdicts.ground_truth) == len(GT)
    assert {o.status for o in verdicts.objects} == {"matched"} and verdicts.OMQ == scores.OMQ
    assert as_sent(verdicts) == raw.get(f"/v1/jobs/{done}/evaluation/objects").json()


def test_the_exports_events_health_and_metrics(api, raw, done):
    ply = api.map_ply(done)
    assert ply.startswith(b"ply\nformat binary_little_endian 1.0\n") and ply == raw.get(f"/v1/jobs/{done}/map.ply").content
    assert f"element vertex {8 * len(GT)}\n".encode() in ply
    books = api.map_ply(done, class_="book")
    assert b"element vertex 16\n" in books
    glb = api.map_glb(done)
    assert glb[:4] == b"glTF" and glb == raw.get(f"/v1/jobs/{done}/map.glb").content
    events = list(api.map_events(done))
    assert events[0].event == "snapshot" and len(events[0].data["objects"]) == len(GT)
    assert events[-1].event == "end" and events[-1].data == {"state": "completed"}
    assert {e.event for e in events[1:-1]} == {"progress"}
    assert events[-2].data["frames"] == {"total": FRAMES, "sent": FRAMES, "fused": FRAMES}
    health = api.health()
    assert health.services["mapper"] == ["m1"] and health.services["source"] == ["src1"]
    assert health.status == "degraded" and "detector2d workers" in health.missing   # no detectors here
    assert as_sent(health) == raw.get("/v1/health").json()
    text = api.metrics()
    assert "# TYPE fusemap_http_requests_total counter" in text
    assert all(f'service="{name}"' in text for name in ("api", "coordinator", "mapper", "source"))
    assert api.metrics(openmetrics=True).rstrip().endswith("# EOF")


def test_each_error_status_is_its_exception(api, api_url, done):
    with pytest.raises(NotFound) as e:
        api.get_job("nope")
    assert (e.value.status, e.value.field, e.value.error) == (404, "job", "no job 'nope'")
    with pytest.raises(NotFound) as e:
        api.get_object(done, 99999)
    assert (e.value.status, e.value.field) == (404, "object")
    with pytest.raises(BadRequest) as e:
        api.create_job(SCENE, "best")
    assert (e.value.status, e.value.field) == (400, "mode")
    with pytest.raises(BadRequest) as e:
        api.create_job(SCENE, options={"frames": True})
    assert (e.value.status, e.value.field) == (422, "options.frames")
    with pytest.raises(BadRequest) as e:
        api.list_objects(done, region="1,2")
    assert (e.value.status, e.value.field) == (400, "region")
    with pytest.raises(Forbidden) as e:
        api.create_job("../outside")                                     # a path that leaves the data root
    assert (e.value.status, e.value.field) == (403, "source")
    with pytest.raises(Conflict) as e:
        api.cancel_job(done)
    assert (e.value.status, e.value.field) == (409, "job") and "completed" in e.value.error
    with Client(api_url) as anonymous:                                   # no token
        with pytest.raises(Unauthorized) as e:
            anonymous.create_job("live")
        assert (e.value.status, e.value.field) == (401, "authorization")
        assert anonymous.get_job(done).id == done                        # reading needs none
    assert isinstance(e.value, ApiError)


def test_too_many_jobs_cancel_delete_and_unavailable(api, stack, done):
    live = [api.create_job("live").id for _ in range(2)]                 # the coordinator runs two at once
    with pytest.raises(TooManyJobs) as e:
        api.create_job("live")
    assert e.value.status == 429 and e.value.field == "jobs" and e.value.retry_after == 10
    with pytest.raises(JobTimeout) as e:
        api.wait_for_job(live[0], timeout=0.2, poll=0.05)
    assert e.value.job.id == live[0] and e.value.job.state is JobState.RUNNING
    with pytest.raises(Conflict):
        api.delete_job(live[0])                                           # running: cancel it first
    assert api.cancel_job(live[0]).state == "cancelled"
    assert api.wait_for_job(live[0], timeout=30).state is JobState.CANCELLED
    api.delete_job(live[0])
    with pytest.raises(NotFound):
        api.get_job(live[0])
    assert [j.id for j in api.iter_jobs()] == [done, live[1]]
    stack.mapper.close()                                                  # no mapper: no map to give

    def unavailable():
        try:
            api.get_map(live[1])
        except Unavailable as e:
            return e

    e = wait_until(unavailable, 20, what="GET map answered 503 once the mapper is gone")
    assert (e.status, e.field) == (503, "map") and "the mapper instance m1, which holds this job's map, is not up" in e.error


def test_an_api_that_is_not_there_is_unreachable():
    url = f"http://127.0.0.1:{free_port()}"
    with Client(url, timeout=5) as nobody:
        with pytest.raises(ApiUnreachable) as e:
            nobody.health()
    assert e.value.url == url and e.value.reason.startswith("ConnectError")


class NotTheApi(BaseHTTPRequestHandler):
    """Another server at the address: a web page for /v1/health, a proxy's 502 for anything else."""

    def do_GET(self):
        page, status = (b"<html>welcome</html>", 200) if self.path == "/v1/health" else (b"Bad Gateway", 502)
        self.send_response(status)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(page)))
        self.end_headers()
        self.wfile.write(page)

    def log_message(self, *args):
        pass


def test_a_server_that_is_not_the_api_gives_unexpected_answers_and_server_errors():
    server = ThreadingHTTPServer(("127.0.0.1", 0), NotTheApi)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with Client(f"http://127.0.0.1:{server.server_port}") as other:
            with pytest.raises(UnexpectedAnswer) as e:
                other.health()
            assert e.value.status == 200 and e.value.body == "<html>welcome</html>"
            with pytest.raises(ServerError) as e:
                other.get_job("j1")
            assert (e.value.status, e.value.error, e.value.field, e.value.retry_after) == (502, "Bad Gateway", "", None)
    finally:
        server.shutdown()
        server.server_close()


def test_the_async_client(api_url, raw):
    async def go():
        async with AsyncClient(api_url, token=TOKEN, timeout=60) as api:
            created = await api.create_job(JOB["source"], JOB["mode"], JOB["options"])
            seen = []

            async def show(job):
                seen.append(job.frames.fused)

            job = await api.wait_for_job(created.id, timeout=120, poll=0.05, on_progress=show)
            objects = [o async for o in api.iter_objects(created.id, page=4)]
            events = [e.event async for e in api.map_events(created.id)]
            scores, glb, health = await asyncio.gather(api.get_evaluation(created.id), api.map_glb(created.id),
                                                       api.health())
            jobs = [j.id async for j in api.iter_jobs()]
            with pytest.raises(NotFound) as missing:
                await api.get_map("nope")
            with pytest.raises(Conflict):
                await api.cancel_job(created.id)
            return created, job, seen, objects, events, scores, glb, health, jobs, missing.value

    created, job, seen, objects, events, scores, glb, health, jobs, missing = asyncio.run(go())
    assert job.state is JobState.COMPLETED and seen[-1] == FRAMES and seen == sorted(seen)
    assert as_sent(job) == {**raw.get(f"/v1/jobs/{created.id}").json(), "workers": job.workers}
    assert len(objects) == len(GT) and [o.id for o in objects] == [o["id"] for o in
                                                                    raw.get(f"/v1/jobs/{created.id}/map/objects").json()["objects"]]
    assert events[0] == "snapshot" and events[-1] == "end"
    assert (scores.TP, scores.FN) == (len(GT), 0) and glb[:4] == b"glTF" and health.services["mapper"] == ["m1"]
    assert jobs == [created.id]
    assert (missing.status, missing.field) == (404, "job")


def test_the_client_takes_the_environments_api_and_token(api_url, monkeypatch):
    monkeypatch.setenv("FUSEMAP_API", api_url + "/")
    monkeypatch.setenv("FUSEMAP_API_TOKEN", TOKEN)
    with Client.from_env() as api:
        assert api.url == api_url
        live = api.create_job("live")                                      # the token went with it
        assert api.cancel_job(live.id).state == "cancelled"
        assert api.wait_for_job(live.id, timeout=30).state is JobState.CANCELLED

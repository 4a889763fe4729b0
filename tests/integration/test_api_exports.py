"""A job's map as 3D files and pictures through the real API on a real router, with the real
mapper service and a stand-in for fusion (it turns each published frame into fused detections of
the scene's own objects):

- ``GET /jobs/{id}/map.ply`` and ``/map.glb`` read back with trimesh and open3d hold one box per
  object of ``GET /jobs/{id}/map/objects`` (the filters apply), in place and named;
- ``fusemap job --source live --out --rerun`` against it (a bridge publishing the frames) writes
  map.png / .ply / .glb and a recording that holds the frames, detections and map updates it
  heard on the bus.

The whole stack (real detectors and fusion) is tests/stack: see the slow test at the end.
"""

from __future__ import annotations

import io
import threading

import httpx
import numpy as np
import pytest
import trimesh
import uvicorn

from tests.conftest import free_port
from fusemap.runtime.bus import BusConfig, open_session, payload_bytes, publish, wait_for
from fusemap.sim.world import World
from fusemap.types import CLASS_LIST
from fusemap.runtime.bridge import LiveBridge
from proto import FrameMessage, FusedDetections, keys
from tests.conftest import view_of
from tests.waiting import wait_until
from services.api.app import create_app
from services.coordinator.main import CoordinatorService
from services.mapper.main import MapperService
from tests.owners import OwnerKey

C = len(CLASS_LIST)
SCENE = "office:5"
GT = World.build(SCENE, 0, "day").ground_truth()["objects"]
SEEN = GT[:12]                                    # what the stand-in detects in every frame


TV = [0.0, -3.9, 1.2]


def fused_for(job: str, seq: int, extra: bool = False) -> bytes:
    """Fused detections of SEEN (and, with ``extra``, of a one-off box that the mapper prunes:
    the frames without it saw its place)."""
    objs = SEEN + ([{"class": "tv", "centroid": TV, "extent": [1.0, 0.1, 0.6]}] if extra else [])
    p = np.full((len(objs), C), 0.3 / (C - 1), np.float32)
    for i, o in enumerate(objs):
        p[i, CLASS_LIST.index(o["class"])] = 0.7
    p /= p.sum(axis=1, keepdims=True)
    return FusedDetections(job, seq, float(seq), "fused+propsel", np.array([o["centroid"] for o in objs]),
                           np.array([o["extent"] for o in objs]), p, np.full(len(objs), 0.9, np.float32),
                           ["both"] * len(objs), timings={"fuse": 0.01}, **({} if extra else view_of(TV))).encode()


class StandInFusion:
    """Answers every job's frames with :func:`fused_for` (a one-off extra box in frame 0)."""

    def __init__(self, bus: BusConfig):
        self.session = open_session(bus)
        self.frames: dict[str, int] = {}
        self.sub = self.session.declare_subscriber(keys.ALL_JOB_FRAMES, self._on_frame)
        self.owner_key = OwnerKey(self.session)        # the coordinator hands it every job

    def _on_frame(self, sample) -> None:
        msg = FrameMessage.decode(payload_bytes(sample))
        self.frames[msg.job] = self.frames.get(msg.job, 0) + 1
        publish(self.session, keys.fused(msg.job), fused_for(msg.job, msg.seq, extra=msg.seq == 0))

    def close(self) -> None:
        self.sub.undeclare()
        self.owner_key.close()
        self.session.close()


@pytest.fixture
def api(router, tmp_path):
    bus = BusConfig(mode="client", connect=[router])
    mapper = MapperService(state_dir=tmp_path / "mapper", mapper_grace=10, bus=bus, instance="m1")
    fusion = StandInFusion(bus)
    coordinator = CoordinatorService(bus=bus, job_stall_timeout=30.0)
    app = create_app(bus=bus, data_root=tmp_path / "data")
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error", lifespan="on"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    assert wait_for(lambda: server.started, 20)
    session = open_session(bus)
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
        client.router, client.session, client.fusion = router, session, fusion
        yield client
    server.should_exit = True
    thread.join(timeout=10)
    session.close()
    fusion.close()
    coordinator.close()
    mapper.close()


@pytest.fixture
def live_map(api):
    """A live job whose bridge has had three frames fused: the map holds SEEN and the one-off."""
    job = api.post("/jobs", json={"source": "live"}).json()["id"]
    wait_until(lambda: mapper_heard_the_start(api, job), 15, what=f"the mapper's (empty) map of {job}")
    for seq in range(3):
        publish(api.session, keys.fused(job), fused_for(job, seq, extra=seq == 0))
    assert wait_for(lambda: api.get(f"/jobs/{job}/map").json().get("frames") == 3, 15)   # all three integrated
    assert api.get(f"/jobs/{job}/map/objects").json().get("count") == len(SEEN) + 1
    return job, api.get(f"/jobs/{job}/map/objects").json()["objects"]


def mapper_heard_the_start(client: httpx.Client, job: str) -> bool:
    """The mapper holds the job's map, with no frame yet: it heard the start control (the map
    exists from then on; before, the API answers that there is none)."""
    return client.get(f"/jobs/{job}/map").json().get("frames") == 0


def names(objects) -> list[str]:
    return sorted(f"{o['id']} {o['class']} {o['probability']:.2f}" for o in objects)


def test_map_glb_has_one_named_box_node_per_map_object(api, live_map):
    job, objects = live_map
    r = api.get(f"/jobs/{job}/map.glb")
    assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
    assert r.headers["content-disposition"] == f'attachment; filename="{job}-map.glb"'
    scene = trimesh.load(io.BytesIO(r.content), file_type="glb")
    assert sorted(scene.graph.nodes_geometry) == names(objects) and len(objects) == 13
    for o in objects:
        T, g = scene.graph.get(f"{o['id']} {o['class']} {o['probability']:.2f}", frame_from="map")
        corners = trimesh.transform_points(scene.geometry[g].vertices, T)
        np.testing.assert_allclose(corners.mean(0), o["centroid"], atol=1e-5)
        np.testing.assert_allclose(corners.max(0) - corners.min(0), np.maximum(o["extent"], 1e-3), atol=1e-5)


def test_map_ply_has_one_box_component_per_map_object(api, live_map, tmp_path):
    o3d = pytest.importorskip("open3d")
    job, objects = live_map
    r = api.get(f"/jobs/{job}/map.ply")
    assert r.status_code == 200 and r.content.startswith(b"ply\nformat binary_little_endian")
    mesh = trimesh.load(io.BytesIO(r.content), file_type="ply", process=False)
    ids = mesh.metadata["_ply_raw"]["vertex"]["data"]["object_id"].ravel()
    assert sorted(set(ids.tolist())) == sorted(o["id"] for o in objects)
    assert len(mesh.split(only_watertight=False)) == len(objects)
    path = tmp_path / "m.ply"
    path.write_bytes(r.content)
    _, per_cluster, _ = o3d.io.read_triangle_mesh(str(path)).cluster_connected_triangles()
    assert len(per_cluster) == len(objects) and set(np.asarray(per_cluster)) == {12}
    glb = tmp_path / "m.glb"
    glb.write_bytes(api.get(f"/jobs/{job}/map.glb").content)
    _, per_cluster, _ = o3d.io.read_triangle_mesh(str(glb)).cluster_connected_triangles()
    assert len(per_cluster) == len(objects)


def test_the_exports_take_the_objects_filters_and_errors(api, live_map):
    job, objects = live_map
    chairs = [o for o in objects if o["class"] == "chair"]
    assert chairs
    scene = trimesh.load(io.BytesIO(api.get(f"/jobs/{job}/map.glb", params={"class": "chair"}).content),
                         file_type="glb")
    assert sorted(scene.graph.nodes_geometry) == names(chairs)
    ply = api.get(f"/jobs/{job}/map.ply", params={"region": "-100,-100,2.0,100,100,100"}).content
    assert b"element vertex 0" in ply                 # nothing has its centroid 2 m up
    r = api.get(f"/jobs/{job}/map.glb", params={"class": "dragon"})
    assert r.status_code == 400 and r.json() == {"error": "unknown class 'dragon'", "field": "class"}
    r = api.get("/jobs/nope/map.ply")
    assert r.status_code == 404 and "no job" in r.json()["error"]


class Bridge(threading.Thread):
    """A robot bridge for the live job ``fusemap job --source live --bridge-token-file FILE``
    creates: once the file holds the job's id and bridge token, it publishes three rendered
    office:5 frames and the end of the stream (with the token)."""

    def __init__(self, client: httpx.Client, session, token_file, n: int = 3):
        super().__init__(daemon=True)
        self.client, self.session, self.token_file, self.n, self.job = client, session, token_file, n, None

    def run(self) -> None:
        from fusemap.runtime.wire import frame_message

        assert wait_for(self.token_file.exists, 30)
        self.job, token = self.token_file.read_text().split()
        bridge = LiveBridge(self.session, self.job, token)
        wait_until(lambda: mapper_heard_the_start(self.client, self.job), 30, what=f"the mapper's map of {self.job}")
        # the recorder is listening: a publisher of the job's map updates, whose one subscriber
        # here is the recorder (declared after its frames and fused ones), sees it matched
        updates = self.session.declare_publisher(keys.map_updates(self.job))
        try:
            wait_until(lambda: updates.matching_status.matching, 30, what="the recorder's subscriptions")
        finally:
            updates.undeclare()
        for frame in World.build(SCENE, 0, "day").frames(self.n, 64, 48):
            bridge.send(frame_message(self.job, frame))
        bridge.end()


def test_fusemap_job_writes_the_files_and_records_the_bus(api, tmp_path, monkeypatch, capsys):
    pytest.importorskip("rerun")
    from fusemap.cli import main
    from fusemap.viz.rerun_log import logged_boxes, recording_summary

    monkeypatch.setenv("FUSEMAP_ROUTER", api.router)
    out, rrd = tmp_path / "out", tmp_path / "job.rrd"
    with httpx.Client(base_url=str(api.base_url), timeout=30) as own:       # the bridge's own connection
        token_file = tmp_path / "bridge-token"
        bridge = Bridge(own, api.session, token_file)
        bridge.start()
        code = main(["job", "--api", str(api.base_url), "--source", "live", "--out", str(out), "--rerun", str(rrd),
                     "--timeout", "120", "--bridge-token-file", str(token_file)])
        bridge.join(30)
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert token_file.stat().st_mode & 0o777 == 0o600 and "bridge token" not in printed.err
    assert "no bus" not in printed.err
    assert f"wrote {rrd} (3 frames, 3 detection sets," in printed.out
    final = api.get(f"/jobs/{bridge.job}/map/objects").json()
    assert final["complete"] and final["count"] == len(SEEN)        # the one-off box was pruned
    # the files beside results.json hold the final map
    scene = trimesh.load(out / "map.glb")
    assert sorted(scene.graph.nodes_geometry) == names(final["objects"])
    assert len(trimesh.load(out / "map.ply", process=False).split(only_watertight=False)) == len(SEEN)
    assert (out / "map.png").stat().st_size > 50_000 and (out / "results.json").exists()
    # the recording: each frame's camera and images, detections, the map growing, then pruned
    rows = recording_summary(rrd)
    assert rows["/world/camera/image/rgb"] == 3 and rows["/world/camera/image/depth"] == 3
    assert rows["/world/camera"] == 6 and rows["/world/detections"] == 3
    assert logged_boxes(rrd, "world/detections")[0][-1] == "tv 0.70"
    maps = logged_boxes(rrd)
    assert len(maps[0]) == len(SEEN) + 1                             # frame 0: with the one-off box
    assert len(maps[3]) == len(SEEN) and sorted(maps[3]) == names(final["objects"])   # after the last frame


@pytest.mark.slow
def test_the_whole_stack_job_exports_load_back_with_one_box_per_object(tmp_path, monkeypatch, capsys):
    """The real stack (compose file's commands): a small office:5 job, then its PLY and glTF from
    the API and from ``fusemap job --out``, each read back by trimesh and open3d."""
    o3d = pytest.importorskip("open3d")
    from fusemap.cli import main
    from fusemap.runtime.stack import Stack

    router = f"tcp/127.0.0.1:{free_port()}"
    stack = Stack(tmp_path / "stack", router=router, api_port=free_port(),
                  extra_env={"FUSEMAP_MAPPER_GRACE": "20", "FUSEMAP_JOB_STALL_TIMEOUT": "120"})
    stack.start()
    try:
        stack.wait_healthy(180)
        monkeypatch.setenv("FUSEMAP_ROUTER", router)
        out = tmp_path / "out"
        assert main(["job", "--api", stack.url, "--source", SCENE, "--option", "frames=12", "--option", "size=320x240",
                     "--option", "time=day", "--out", str(out), "--rerun", str(out / "job.rrd")]) == 0
        with httpx.Client(base_url=stack.url, timeout=60) as c:
            job = c.get("/jobs").json()["jobs"][-1]["id"]
            objects = c.get(f"/jobs/{job}/map/objects").json()["objects"]
            (tmp_path / "api.glb").write_bytes(c.get(f"/jobs/{job}/map.glb").content)
            (tmp_path / "api.ply").write_bytes(c.get(f"/jobs/{job}/map.ply").content)
        assert len(objects) > 10
        for path in (out / "map.ply", out / "map.glb", tmp_path / "api.ply", tmp_path / "api.glb"):
            _, per_cluster, _ = o3d.io.read_triangle_mesh(str(path)).cluster_connected_triangles()
            assert len(per_cluster) == len(objects), path
            loaded = trimesh.load(path, process=False) if path.suffix == ".ply" else trimesh.load(path)
            n = len(loaded.split(only_watertight=False)) if path.suffix == ".ply" else len(loaded.graph.nodes_geometry)
            assert n == len(objects), path
        assert (out / "map.glb").read_bytes() == (tmp_path / "api.glb").read_bytes()
        from fusemap.viz.rerun_log import logged_boxes
        maps = logged_boxes(out / "job.rrd")
        assert len(maps[max(maps)]) == len(objects) and len(maps) >= 12
    finally:
        stack.stop()

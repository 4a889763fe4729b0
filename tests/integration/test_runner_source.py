"""The job coordinator and the source service on a real zenoh router: the coordinator asks the
source service to stream a job (scene or sequence), follows its SourceStatus, counts the fused
frames and waits for the mapper; cancel reaches the source; a source that goes away fails the
job; and the API process itself never imports open3d (it runs here with open3d made unimportable)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from fusemap.runtime.bus import BusConfig, open_session, payload_bytes, publish, wait_for
from fusemap.types.classes import CLASS_LIST
from proto import ErrorReply, FrameMessage, FusedDetections, ProtoError, SourceRequest, SourceStatus, keys
from services.api.app import create_app
from services.coordinator.main import CoordinatorService
from fusemap.jobs.coordinator import NO_SOURCE, JobCoordinator
from services.mapper.main import MapperService
from services.source.main import SourceService, fused_seq
from tests.conftest import coordinating, free_port, real_tum_samples, wait_state
from tests.owners import OwnerKey
from tests.waiting import wait_until

REPO = Path(__file__).resolve().parents[2]
TUM = real_tum_samples()
TINY = {"source": "miniroom:1", "mode": "3d", "options": {"frames": 5, "size": "64x48", "time": "day"}}


class Pause:
    """An event turned round: while it is set, :meth:`wait_cleared` blocks (the fake fusion's
    answers are held back); ``clear()`` lets them go."""

    def __init__(self):
        self._cleared = threading.Event()
        self._cleared.set()

    def set(self) -> None:
        self._cleared.clear()

    def clear(self) -> None:
        self._cleared.set()

    def is_set(self) -> bool:
        return not self._cleared.is_set()

    def wait_cleared(self) -> None:
        self._cleared.wait()


class FakeFusion:
    """Answers every frame with an empty FusedDetections, as the fusion service would with no
    detection; ``paused`` holds the answers back (a pipeline that does not keep up)."""

    def __init__(self, bus_config: BusConfig):
        self.session = open_session(bus_config)
        self.paused = Pause()
        self.frames: list[FrameMessage] = []
        self.sub = self.session.declare_subscriber(keys.ALL_JOB_FRAMES, self._on_frame)
        self.owner_key = OwnerKey(self.session)        # the coordinator hands it every job

    def _on_frame(self, sample) -> None:
        msg = FrameMessage.decode(payload_bytes(sample))
        self.frames.append(msg)
        self.paused.wait_cleared()
        fused = FusedDetections(msg.job, msg.seq, msg.stamp, "3d", np.zeros((0, 3)), np.zeros((0, 3)),
                                np.zeros((0, len(CLASS_LIST)), np.float32), np.zeros(0, np.float32), [],
                                timings={"fuse": 0.001})
        publish(self.session, keys.fused(msg.job), fused.encode())

    def close(self) -> None:
        self.paused.clear()                                           # a held answer goes, then the subscription
        self.sub.undeclare()
        self.owner_key.close()
        self.session.close()


@pytest.fixture
def pipeline(bus_config, tmp_path):
    """A source service, a mapper, a fake fusion on the test router; ``api()`` makes the app."""
    data = tmp_path / "data"
    (data / "seqs").mkdir(parents=True)
    source = SourceService(bus=bus_config, data_root=data, instance="src1")
    mapper = MapperService(bus=bus_config, state_dir=tmp_path / "mapper", mapper_grace=5, instance="m1")
    fusion = FakeFusion(bus_config)

    class Pipeline:
        def __init__(self):
            self.source, self.mapper, self.fusion, self.data, self.tmp = source, mapper, fusion, data, tmp_path

        @contextmanager
        def api(self, stall_timeout: float = 5.0, delivery: dict | None = None, **kw):
            """The API (a TestClient) and a real coordinator (``delivery``: its waits) for the block."""
            with coordinating(bus_config, job_stall_timeout=stall_timeout, delivery=delivery) as coordinator, \
                    TestClient(create_app(bus=bus_config, data_root=data, **kw)) as client:
                client.coordinator = coordinator.coordinator
                yield client

    try:
        yield Pipeline()
    finally:
        fusion.close()
        mapper.close()
        source.close()


def delivered(n: int, total: int | None = None) -> dict:
    """The frames of a job whose map holds every one of its ``n`` frames (none failed, lost or re-sent)."""
    return {"total": n if total is None else total, "sent": n, "fused": n, "failed": 0, "skipped": 0, "skipped_lag": 0, "integrated": n, "resent": 0,
            "missing": 0, "failed_seqs": "", "missing_seqs": ""}


def test_a_scene_is_rendered_and_streamed_by_the_source_service(pipeline, monkeypatch, tmp_path):
    monkeypatch.setenv("FUSEMAP_JOBS_STATE_DIR", str(tmp_path / "jobs"))
    with pipeline.api() as client:
        r = client.post("/jobs", json=TINY)
        assert r.status_code == 202, r.text
        job = r.json()["id"]
        body = wait_state(client, job)
        assert body["state"] == "completed", body
        assert body["frames"] == delivered(5) and body["error"] is None
        assert body["has_ground_truth"] and client.get(f"/jobs/{job}/evaluation").status_code == 200
        assert client.get(f"/jobs/{job}/map").json()["frames"] == 5
    stream = pipeline.source.streams[job]
    assert stream.state == "ended" and stream.frames_sent == 5
    assert (pipeline.data / "cache" / "synthetic").is_dir()           # rendered into the source's data root
    assert sorted(f.seq for f in pipeline.fusion.frames if f.job == job) == list(range(5))


def test_cancel_reaches_the_source_service(pipeline, monkeypatch, tmp_path):
    monkeypatch.setenv("FUSEMAP_JOBS_STATE_DIR", str(tmp_path / "jobs"))
    pipeline.fusion.paused.set()
    with pipeline.api() as client:
        job = client.post("/jobs", json={**TINY, "options": {**TINY["options"], "frames": 12, "window": 2}}).json()["id"]
        assert wait_for(lambda: client.get(f"/jobs/{job}").json()["frames"]["sent"] == 2, 30)
        r = client.post(f"/jobs/{job}/cancel")
        assert r.status_code == 202 and r.json()["state"] == "cancelling"
        body = wait_state(client, job)
        assert body["state"] == "cancelled" and body["frames"]["sent"] == 2
        assert wait_for(lambda: pipeline.source.streams[job].state == "cancelled", 10)
        pipeline.fusion.paused.clear()
        pipeline.source.streams[job].thread.join(10)                       # the stream's sender has ended
        assert pipeline.source.streams[job].frames_sent == 2               # no frame after the cancel
        assert client.post(f"/jobs/{job}/cancel").status_code == 409


def test_at_window_1_each_frame_waits_for_the_last_one_fused(pipeline, monkeypatch, tmp_path):
    monkeypatch.setenv("FUSEMAP_JOBS_STATE_DIR", str(tmp_path / "jobs"))
    with pipeline.api() as client:
        job = client.post("/jobs", json={**TINY, "options": {**TINY["options"], "window": 1}}).json()["id"]
        body = wait_state(client, job)
        assert body["state"] == "completed" and body["frames"] == delivered(5), body
    assert [f.seq for f in pipeline.fusion.frames if f.job == job] == list(range(5))


def test_back_pressure_reads_only_the_seq_of_a_fused_message():
    fused = FusedDetections("j1", 7, 0.0, "3d", np.zeros((0, 3)), np.zeros((0, 3)),
                            np.zeros((0, len(CLASS_LIST)), np.float32), np.zeros(0, np.float32), [])
    assert fused_seq(fused.encode(), "j1") == 7
    with pytest.raises(ProtoError, match="job"):
        fused_seq(fused.encode(), "j2")
    with pytest.raises(ProtoError):
        fused_seq(b"\x00 not msgpack", "j1")
    with pytest.raises(ProtoError, match="type"):
        fused_seq(ErrorReply("x").encode(), "j1")


@pytest.mark.parametrize("how", ["stopped", "killed"])
def test_a_source_service_that_goes_away_fails_the_job(pipeline, monkeypatch, tmp_path, how):
    monkeypatch.setenv("FUSEMAP_JOBS_STATE_DIR", str(tmp_path / "jobs"))
    pipeline.fusion.paused.set()
    # a source gone without a word fails the job after source_lost: 2 s here, not the default 15
    with pipeline.api(delivery={"source_lost": 2.0}) as client:
        job = client.post("/jobs", json={**TINY, "options": {**TINY["options"], "frames": 12}}).json()["id"]
        assert wait_for(lambda: client.get(f"/jobs/{job}").json()["frames"]["sent"] == 4, 30)
        if how == "stopped":
            pipeline.source.close()            # it says so in a last SourceStatus
        else:
            pipeline.source.session.close()    # no word: its liveliness token goes, as when it is killed
        body = wait_state(client, job, timeout=20)
        assert body["state"] == "failed" and "source service src1 stopped" in body["error"], body
    pipeline.fusion.paused.clear()


def test_with_no_source_service_a_job_fails_saying_so(bus_config, bus):
    coordinator = JobCoordinator(bus(), source_wait=0.3)
    try:
        job = coordinator.create("office:2", "3d", {"frames": 3})
        assert job.state == "failed" and job.error == NO_SOURCE
        live = coordinator.create("live", "3d")                            # a live job needs no source service
        assert live.state == "running"
    finally:
        coordinator.close()


def test_the_source_service_refuses_what_it_cannot_serve(pipeline, bus):
    session = bus()
    (pipeline.data / "seqs" / "broken").mkdir()
    (pipeline.data / "seqs" / "broken" / "sequence.json").write_text("{not json")

    def ask(source, kind, **options):
        (reply,) = list(session.get(keys.source_open("src1"), payload=SourceRequest("j1", source, kind, "3d", options).encode(),
                                    timeout=10))
        return ErrorReply.decode(payload_bytes(reply.err)) if reply.ok is None else SourceStatus.decode(payload_bytes(reply.ok))

    cases = [("../../etc", "sequence", {}, "refused", "outside the data root"),
             ("seqs/missing", "sequence", {}, "not_found", "no sequence 'seqs/missing'"),
             ("seqs/broken", "sequence", {}, "bad_sequence", "seqs/broken/sequence.json"),
             ("castle:1", "synthetic", {}, "bad_request", "unknown environment"),
             ("office:2", "synthetic", {"frames": 0}, "bad_request", "from 1 to 2000")]
    for source, kind, options, code, words in cases:
        err = ask(source, kind, **options)
        assert isinstance(err, ErrorReply) and err.code == code and words in err.message, (source, err)
        assert str(pipeline.data) not in err.message                        # paths are relative to the data root
    (reply,) = list(session.get(keys.source_open("src1"), payload=b"junk", timeout=10))
    assert reply.ok is None and "not a msgpack message" in ErrorReply.decode(payload_bytes(reply.err)).message


@pytest.mark.skipif(not TUM, reason="no real TUM RGB-D sample under tests/data/tum_*")
def test_a_real_tum_sequence_runs_through_a_job(pipeline, monkeypatch, tmp_path):
    monkeypatch.setenv("FUSEMAP_JOBS_STATE_DIR", str(tmp_path / "jobs"))
    shutil.copytree(TUM[0], pipeline.data / "seqs" / TUM[0].name)
    with pipeline.api() as client:
        r = client.post("/jobs", json={"source": f"seqs/{TUM[0].name}", "mode": "3d"})
        assert r.status_code == 202, r.text
        body = wait_state(client, r.json()["id"])
        n = len([line for line in (TUM[0] / "rgb.txt").read_text().splitlines() if line and not line.startswith("#")])
        assert body["state"] == "completed" and body["frames"] == delivered(n), body
        assert body["kind"] == "sequence" and not body["has_ground_truth"]
    frames = sorted((f for f in pipeline.fusion.frames if f.job == r.json()["id"]), key=lambda f: f.seq)
    assert [f.rgb.shape for f in frames] == [(480, 640, 3)] * n and all(f.depth.dtype == np.uint16 for f in frames)
    assert all(np.count_nonzero(f.depth) > 0.3 * f.depth.size for f in frames)     # real Kinect depth, mostly valid
    check_against_the_files(TUM[0], frames)


# TUM's calibrated colour cameras (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats)
FREIBURG = {"freiburg1": (517.3, 516.5, 318.6, 255.3), "freiburg2": (520.9, 521.0, 325.1, 249.7),
            "freiburg3": (535.4, 539.2, 320.1, 247.6)}


def _listed(path: Path) -> list[list[str]]:
    return [line.split() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]


def _quaternion_matrix(t, q) -> np.ndarray:
    """T from TUM's "tx ty tz qx qy qz qw", by the rotation-vector route (not the reader's formula)."""
    x, y, z, w = np.asarray(q, float) / np.linalg.norm(q)
    angle = 2 * np.arctan2(np.linalg.norm([x, y, z]), w)
    axis = np.array([x, y, z]) / max(np.linalg.norm([x, y, z]), 1e-12)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    T[:3, 3] = t
    return T


def check_against_the_files(folder: Path, frames) -> None:
    """What travelled is what the files hold, decoded without open3d (PIL): the colour image, the
    depth (TUM's 5000 units per metre, sent in millimetres), the camera's pose at the nearest
    ground-truth stamp and freiburg1's intrinsics."""
    Image = pytest.importorskip("PIL.Image")
    rgb, depth, truth = _listed(folder / "rgb.txt"), _listed(folder / "depth.txt"), _listed(folder / "groundtruth.txt")
    stamps = np.array([float(g[0]) for g in truth])
    for frame, (stamp, rgb_file) in zip(frames, rgb):
        assert np.array_equal(frame.rgb, np.asarray(Image.open(folder / rgb_file).convert("RGB")))
        d_stamp, d_file = min(depth, key=lambda d: abs(float(d[0]) - float(stamp)))
        raw = np.asarray(Image.open(folder / d_file)).astype(np.float64)
        assert raw.shape == frame.depth.shape and abs(float(d_stamp) - float(stamp)) < 0.02
        assert np.abs(frame.depth - raw / 5.0).max() <= 0.5 + 1e-6          # 5000 per metre -> millimetres
        g = truth[int(np.argmin(np.abs(stamps - float(stamp))))]
        assert np.allclose(frame.T_map_cam, _quaternion_matrix([float(v) for v in g[1:4]], [float(v) for v in g[4:8]]),
                           atol=1e-9)
        camera = next((c for c in FREIBURG if c in folder.name or c.replace("eiburg", "") in folder.name), None)
        if camera:
            fx, fy, cx, cy = FREIBURG[camera]
            assert np.allclose(frame.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        assert frame.stamp == pytest.approx(float(stamp))


def test_the_api_process_never_imports_open3d(router, bus_config, tmp_path):
    """The API as its own process, with open3d made unimportable: scenes and sequences still
    run (the source service, here in the test process, renders and reads them)."""
    data = tmp_path / "data"
    (data / "seqs").mkdir(parents=True)
    if TUM:
        shutil.copytree(TUM[0], data / "seqs" / TUM[0].name)      # its name tells the reader the freiburg camera
    source = SourceService(bus=bus_config, data_root=data, instance="src1")
    # no fusion or mapper instance to wait for: a job waits 0.5 s for them (source_wait), not 5;
    # the source it needs is seen before any job is asked for
    coordinator = CoordinatorService(bus=bus_config, job_stall_timeout=2.0, source_wait=0.5)
    wait_until(lambda: coordinator.coordinator._sources.ids("source") == ["src1"], 10,
               what="the coordinator sees the source service")
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("FUSEMAP_")}
    env.update({"FUSEMAP_ZENOH_CONNECT": router, "FUSEMAP_API_PORT": str(port), "FUSEMAP_API_HOST": "127.0.0.1",
                "FUSEMAP_DATA_ROOT": str(tmp_path / "api-data")})
    boot = "import runpy, sys; sys.modules['open3d'] = None; runpy.run_module('services.api.main', run_name='__main__')"
    api = subprocess.Popen([sys.executable, "-c", boot], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            def up():
                try:
                    return client.get("/jobs").status_code == 200
                except httpx.TransportError:
                    return False
            assert wait_for(up, 30), api.stdout.read1().decode() if api.poll() is not None else "API did not start"
            jobs = [client.post("/jobs", json={**TINY, "options": {**TINY["options"], "frames": 6}}).json()["id"]]
            if TUM:
                jobs.append(client.post("/jobs", json={"source": f"seqs/{TUM[0].name}"}).json()["id"])
            assert client.post("/jobs", json={"source": "seqs/missing"}).status_code == 404
            assert client.post("/jobs", json={"source": "seqs"}).status_code == 422
            for job in jobs:                            # no fusion service: each fails waiting, after 4 frames
                body = wait_state(client, job, timeout=120)
                assert body["state"] == "failed" and "fusion service" in body["error"], body
                assert body["frames"]["sent"] == 4 and body["frames"]["total"] in (5, 6)
    finally:
        api.terminate()
        out = api.communicate(timeout=20)[0].decode()
        coordinator.close()
        source.close()
    assert "open3d" not in out and "Traceback" not in out, out


@pytest.mark.parametrize("module", ["services.api.app", "services.coordinator.main"])
def test_importing_the_api_or_the_coordinator_imports_no_open3d(module):
    r = subprocess.run([sys.executable, "-c", f"import {module}, sys; assert 'open3d' not in sys.modules"],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr

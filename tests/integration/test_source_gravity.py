"""``options.gravity`` through the real source service on the test router (issue 28): a job's
frames published in a gravity-aligned map frame, one rotation of the recording's poses for the
whole job (a re-send, also from an instance that never streamed the job, gives the same poses);
on TUM's fr1_rpy sample the desk comes out horizontal, a synthetic world tilted on disk comes out
level; ``imu`` reads TUM's accelerometer.txt; what cannot be aligned is refused or fails naming
``options.gravity``, and the service goes on."""

from __future__ import annotations

import os
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from fusemap.runtime.bus import wait_for
from fusemap.runtime.wire import frame_from_message
from fusemap.sequence import TumSequence
from fusemap.sequence import gravity as g
from fusemap.sequence.writer import SequenceWriter
from fusemap.sim.world import World
from fusemap.types.frame import Frame
from proto import ErrorReply, FrameMessage, SourceRequest, SourceStatus
from services.api.app import create_app
from services.source.main import SourceService
from tests.conftest import coordinating
from tests.integration.test_source_service import Bus
from tests.unit.sequence.test_gravity import office_stretch, tilt_transform
from tests.waiting import wait_until

TUM_SAMPLE = Path(__file__).resolve().parents[1] / "data" / "tum_freiburg1_rpy"
Z = np.array([0.0, 0.0, 1.0])


@pytest.fixture
def setup(bus_config, tmp_path):
    """A data root with the TUM sample as ``seqs/desk_freiburg1``, a source service ``src1`` and a Bus
    that answers every frame as fused."""
    data = tmp_path / "data"
    (data / "seqs").mkdir(parents=True)
    shutil.copytree(TUM_SAMPLE, data / "seqs" / "desk_freiburg1")
    source = SourceService(bus=bus_config, data_root=data, instance="src1")
    bus = Bus(bus_config)

    class Setup:
        pass

    s = Setup()
    s.data, s.tmp, s.source, s.bus, s.bus_config = data, tmp_path, source, bus, bus_config
    try:
        yield s
    finally:
        bus.close()
        source.close()


def request(job: str, source: str = "seqs/desk_freiburg1", seqs=None, kind: str = "sequence", **options) -> SourceRequest:
    return SourceRequest(job, source, kind, "3d", options, 4, 30.0,
                         None if seqs is None else np.asarray(seqs, np.int64))


def frames_of(setup, job: str) -> list[FrameMessage]:
    return [f for f in setup.bus.frames if f.job == job]


def stream(setup, job: str, source: str = "seqs/desk_freiburg1", instance: str = "src1", **options) -> list[FrameMessage]:
    """The job streamed to its end; its frames as published, in seq order."""
    status = setup.bus.ask(request(job, source, **options), instance)
    assert isinstance(status, SourceStatus), status
    wait_until(lambda: setup.source.streams[job].state in ("ended", "failed"), 120,
               what=lambda: f"{job} streamed to its end ({setup.source.streams[job].state})")
    assert setup.source.streams[job].state == "ended", setup.source.streams[job].error
    sent = setup.source.streams[job].frames_sent
    wait_until(lambda: len(frames_of(setup, job)) == sent, 10, what=lambda: f"{job}'s {sent} frames recorded")
    return sorted(frames_of(setup, job), key=lambda f: f.seq)


def desk(frames) -> tuple[float, float]:
    """(height m, degrees from horizontal) of the largest horizontal plane of the frames."""
    planes = g.horizontal_planes([frame_from_message(f) for f in frames])
    assert planes, "no horizontal plane"
    height, normal, _ = planes[0]
    return height, g.angle_deg(normal, Z)


def test_a_tum_job_with_gravity_planes_has_the_desk_level_and_resends_the_same_poses(setup):
    raw = stream(setup, "jrec")
    aligned = stream(setup, "jplanes", gravity="planes")
    est = setup.source.streams["jplanes"].gravity
    assert est.method == "planes" and est.support > 5000
    # the estimate the service made is the one the sample gives (estimate_up on the sequence itself)
    assert g.angle_deg(est.up, g.estimate_up(TumSequence(TUM_SAMPLE), "planes").up) < 1e-6
    A = np.eye(4)
    A[:3, :3] = est.rotation
    assert [f.seq for f in aligned] == [f.seq for f in raw] == [0, 1, 2, 3, 4]
    for a, r in zip(aligned, raw):                         # one rotation about the map origin, for every frame
        np.testing.assert_allclose(a.T_map_cam, A @ r.T_map_cam, atol=1e-12)
        assert np.array_equal(a.depth, r.depth)
    (h0, before), (h1, after) = desk(raw), desk(aligned)
    tilt = g.angle_deg(est.up, Z)
    print(f"\nfr1_rpy sample: up {tilt:.2f} deg from the recording's z; desk {before:.2f} deg from horizontal "
          f"as recorded (at {h0:.3f} m), {after:.2f} deg aligned (at {h1:.3f} m)")
    assert 0.7 < h1 < 0.9 and after < 2.5                  # the desk, level (test_gravity.py's tolerance)
    assert after < before

    # a re-send gives the frames the poses the stream gave them; so does an instance that never streamed the job
    status = setup.bus.ask(request("jplanes", seqs=[3, 1], gravity="planes"))
    assert isinstance(status, SourceStatus), status
    wait_until(lambda: len(frames_of(setup, "jplanes")) == 7, 30, what="the re-sent frames")
    other = SourceService(bus=setup.bus_config, data_root=setup.data, instance="src2")
    try:
        status = setup.bus.ask(request("jplanes", seqs=[4], gravity="planes"), "src2")
        assert isinstance(status, SourceStatus) and status.instance == "src2", status
        wait_until(lambda: len(frames_of(setup, "jplanes")) == 8, 60, what="the adopted re-send")
    finally:
        other.close()
    again = frames_of(setup, "jplanes")[5:]
    assert [f.seq for f in again] == [1, 3, 4]
    for f in again:
        assert np.array_equal(f.T_map_cam, aligned[f.seq].T_map_cam), f.seq


def write_tilted_world(path: Path, T: np.ndarray) -> tuple[list[Frame], list]:
    """Eight frames of office:5 (every second of its first 16, 160x120, as test_gravity.py's)
    written as a native sequence with the world tilted by ``T`` (poses and ground truth); the
    untilted frames and the ground truth's centroids as written."""
    world = World.build("office:5", 0, None, "kinect")
    frames = office_stretch(world)
    K = frames[0].K
    gt = world.ground_truth()
    for o in gt["objects"]:
        o["centroid"] = (T[:3, :3] @ o["centroid"] + T[:3, 3]).tolist()
    with SequenceWriter(path, K, 160, 120, name="tilted") as writer:
        for f in frames:
            writer.write(replace(f, T_map_cam=T @ f.T_map_cam))
        writer.write_ground_truth(gt)
    return frames, [o["centroid"] for o in gt["objects"]]


def test_a_synthetic_world_tilted_on_disk_comes_out_level_within_2_degrees(setup):
    T = tilt_transform()                                   # 25 deg off level, yawed and moved
    truth, centroids = write_tilted_world(setup.data / "seqs" / "tilted", T)
    aligned = stream(setup, "jtilted", "seqs/tilted", gravity="planes")
    est = setup.source.streams["jtilted"].gravity
    err = g.angle_deg(est.up, T[:3, :3] @ Z)
    worst = max(g.angle_deg(a.T_map_cam[:3, :3] @ f.T_map_cam[:3, :3].T @ Z, Z) for a, f in zip(aligned, truth))
    print(f"\ntilted office:5: up {err:.3f} deg from the true up; the world's up at most {worst:.3f} deg from "
          f"the aligned z over {len(aligned)} frames")
    assert len(aligned) == 8 and err < 2.0 and worst < 2.0
    # the ground truth the source reports is in the map frame the frames are in
    assert wait_for(lambda: any(s.job == "jtilted" and s.state == "ended" for _, s in setup.bus.statuses), 5)
    ended = next(s for _, s in setup.bus.statuses if s.job == "jtilted" and s.state == "ended")
    np.testing.assert_allclose([o["centroid"] for o in ended.ground_truth["objects"]],
                               np.asarray(centroids) @ est.rotation.T, atol=1e-5)


def test_odometry_then_gravity_aligns_odometrys_poses_and_a_resend_keeps_them(setup):
    odometry = stream(setup, "jodo", poses="odometry")
    aligned = stream(setup, "jodoup", poses="odometry", gravity="planes")
    A = np.eye(4)
    A[:3, :3] = setup.source.streams["jodoup"].gravity.rotation
    for a, o in zip(aligned, odometry):                    # odometry first, then the one rotation
        np.testing.assert_allclose(a.T_map_cam, A @ o.T_map_cam, atol=1e-9)
    assert len(setup.source.streams["jodoup"].poses) == 5  # odometry's poses kept for re-sends, under the alignment
    # the rotation is the one that takes up, estimated in odometry's frame, to z. (The sample's
    # five frames are seconds apart, too far for odometry to track, so its poses, and the desk
    # in them, say nothing of odometry's accuracy: bench/bench_odometry.py measures that.)
    est = setup.source.streams["jodoup"].gravity
    assert g.angle_deg(A[:3, :3] @ est.up, Z) < 1e-6
    setup.bus.ask(request("jodoup", seqs=[2], poses="odometry", gravity="planes"))
    wait_until(lambda: len(frames_of(setup, "jodoup")) == 6, 30, what="the re-sent frame")
    assert np.array_equal(frames_of(setup, "jodoup")[5].T_map_cam, aligned[2].T_map_cam)


def write_accelerometer(path: Path, up: np.ndarray) -> None:
    """TUM's accelerometer.txt for the sample's frames: a still Kinect reading 1 g along ``up``
    (map frame) in its accelerometer's axes, every 10 ms around each frame."""
    lines = ["# accelerometer data", "# timestamp ax ay az"]
    for f in TumSequence(TUM_SAMPLE):
        a = g.KINECT_ACCEL_TO_CAMERA.T @ (g.G * np.asarray(f.T_map_cam)[:3, :3].T @ up)
        lines += [f"{f.stamp + dt:.6f} {a[0]:.6f} {a[1]:.6f} {a[2]:.6f}" for dt in (-0.01, 0.0, 0.01)]
    path.write_text("\n".join(lines) + "\n")


def test_imu_reads_tums_accelerometer_file(setup):
    up = g.rotation_to_z([0.05, -0.03, 1.0]).T @ Z         # 3.3 deg off the recording's z
    write_accelerometer(setup.data / "seqs" / "desk_freiburg1" / "accelerometer.txt", up)
    frames = stream(setup, "jimu", gravity="imu")
    est = setup.source.streams["jimu"].gravity
    assert est.method == "imu" and est.support == 5 and g.angle_deg(est.up, up) < 0.01
    assert all(g.angle_deg(np.asarray(f.T_map_cam)[:3, :3] @ np.asarray(r.T_map_cam)[:3, :3].T @ up, Z) < 0.01
               for f, r in zip(frames, TumSequence(TUM_SAMPLE)))
    stream(setup, "jauto", gravity="auto")                 # auto: the planes first, they are there
    assert setup.source.streams["jauto"].gravity.method == "planes"
    # an accelerometer.txt that links out of the data root is refused, not read
    outside = setup.tmp / "outside.txt"
    shutil.move(setup.data / "seqs" / "desk_freiburg1" / "accelerometer.txt", outside)
    os.symlink(outside, setup.data / "seqs" / "desk_freiburg1" / "accelerometer.txt")
    err = setup.bus.ask(request("jlink", gravity="imu"))
    assert isinstance(err, ErrorReply) and (err.code, err.field) == ("refused", "options.gravity"), err
    assert "seqs/desk_freiburg1/accelerometer.txt" in err.message and str(setup.tmp) not in err.message, err.message


def test_what_cannot_be_aligned_is_refused_or_fails_naming_options_gravity(setup, monkeypatch):
    err = setup.bus.ask(request("jbad", gravity="down"))
    assert isinstance(err, ErrorReply) and (err.code, err.field) == ("bad_request", "options.gravity"), err
    assert err.message == "must be 'recording', 'planes', 'imu' or 'auto'"
    err = setup.bus.ask(request("jimu", gravity="imu"))     # the sample has no accelerometer.txt
    assert (err.code, err.field) == ("bad_request", "options.gravity"), err
    assert err.message == "'imu' reads TUM's accelerometer.txt: seqs/desk_freiburg1 has none (use 'planes' or 'auto')"
    err = setup.bus.ask(request("jscene", "miniroom:1", kind="synthetic", frames=2, gravity="imu"))
    assert (err.code, err.field) == ("bad_request", "options.gravity") and "synthetic scene has none" in err.message
    assert not {"jbad", "jimu", "jscene"} & set(setup.source.streams)

    # a sequence with no valid depth: the job fails saying why, and the service goes on
    K = np.array([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
    with SequenceWriter(setup.data / "seqs" / "dark", K, 32, 24, name="dark") as writer:
        for i in range(3):
            writer.write(Frame(i, float(i), np.zeros((24, 32, 3), np.uint8), np.zeros((24, 32), np.float32), K,
                               np.eye(4)))
    status = setup.bus.ask(request("jdark", "seqs/dark", gravity="planes"))
    assert isinstance(status, SourceStatus), status
    assert wait_for(lambda: setup.source.streams["jdark"].state == "failed", 30)
    error = setup.source.streams["jdark"].error
    assert error.startswith("options.gravity 'planes': none of the 3 frames has valid depth"), error
    assert wait_for(lambda: any(s.job == "jdark" and s.state == "failed" and s.error == error
                                for _, s in setup.bus.statuses), 5)
    assert frames_of(setup, "jdark") == []
    assert len(stream(setup, "jafter", gravity="planes")) == 5

    # the API refuses a bad value and a live job's gravity, naming the field
    monkeypatch.setenv("FUSEMAP_JOBS_STATE_DIR", str(setup.tmp / "jobs"))
    with coordinating(setup.bus_config), TestClient(create_app(bus=setup.bus_config, data_root=setup.data)) as client:
        for body in ({"source": "seqs/desk_freiburg1", "mode": "3d", "options": {"gravity": "down"}},
                     {"source": "live", "mode": "3d", "options": {"gravity": "planes"}}):
            r = client.post("/jobs", json=body)
            assert r.status_code == 400 and r.json()["field"] == "options.gravity", r.text
        assert client.get("/jobs").json()["jobs"] == []

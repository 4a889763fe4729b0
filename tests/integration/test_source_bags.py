"""The source service streams a ROS bag under its data root as it streams a sequence folder (a
real service and a real SourceRequest on the test router): a ROS 1 bag in TUM's layout and a
ROS 2 MCAP bag are opened and their frames published; a truncated bag is refused as a bad
sequence, named relative to the data root, before any frame; a bag without poses streams with
``options.poses: "odometry"`` (odometry's poses from the identity) and is refused without it."""

from __future__ import annotations

import numpy as np

from fusemap.runtime.bus import wait_for
from fusemap.runtime.wire import frame_from_message
from proto import ErrorReply, SourceStatus
from services.source.main import SourceService, odometry_of, with_poses
from tests.integration.test_source_service import Bus, seq_request
from tests.unit.sequence.test_rosbag import tum, write_posed, write_tum_layout  # noqa: F401  (the fixture)


def test_the_source_service_streams_a_bag_and_refuses_a_truncated_one(tum, bus_config, tmp_path):  # noqa: F811
    seq, frames = tum
    root = tmp_path / "data"
    (root / "runs").mkdir(parents=True)
    write_tum_layout(root / "runs" / "tum.bag", frames[:2], seq.K, seq.width, seq.height)
    write_posed(root / "runs" / "r2", frames[:2], seq.K, seq.width, seq.height, storage="mcap")
    (root / "runs" / "cut.bag").write_bytes((root / "runs" / "tum.bag").read_bytes()[:5000])
    source = SourceService(bus=bus_config, data_root=root, instance="src1")
    bus = Bus(bus_config)
    try:
        for job, path in (("jbag1", "runs/tum.bag"), ("jbag2", "runs/r2")):
            status = bus.ask(seq_request(job, path))
            assert isinstance(status, SourceStatus) and status.frames_total == 2, status
            assert wait_for(lambda: bus.seqs(job) == [0, 1] and bus.ended(job), 20), (job, bus.seqs(job))
        # a bag's reader options (the job's options.reader): its topics, not a TUM folder's camera
        status = bus.ask(seq_request("jbag3", "runs/tum.bag", reader={"rgb_topic": "/camera/rgb/image_color"}))
        assert isinstance(status, SourceStatus) and status.frames_total == 2, status
        err = bus.ask(seq_request("jbag4", "runs/tum.bag", reader={"camera": "freiburg1"}))
        assert isinstance(err, ErrorReply) and (err.code, err.field) == ("bad_request", "options.reader.camera"), err
        assert "a rosbag sequence does not take the reader option 'camera'" in err.message
        err = bus.ask(seq_request("jcut", "runs/cut.bag"))
        assert isinstance(err, ErrorReply) and err.code == "bad_sequence", err
        assert err.message.startswith("runs/cut.bag: cannot read the bag") and str(tmp_path) not in err.message
        assert bus.seqs("jcut") == []
    finally:
        bus.close()
        source.close()


def test_a_bag_without_poses_streams_odometrys_poses_and_is_refused_without_them(tum, bus_config, tmp_path):  # noqa: F811
    seq, frames = tum
    root = tmp_path / "data"
    (root / "runs").mkdir(parents=True)
    write_posed(root / "runs" / "no_poses.bag", frames, seq.K, seq.width, seq.height, skip=("pose",))
    source = SourceService(bus=bus_config, data_root=root, instance="src1")
    bus = Bus(bus_config)
    try:
        err = bus.ask(seq_request("jnopose", "runs/no_poses.bag"))
        assert isinstance(err, ErrorReply) and (err.code, err.field) == ("bad_sequence", "source"), err
        assert err.message.startswith("runs/no_poses.bag: no pose source") and str(tmp_path) not in err.message
        assert 'options.poses: "odometry" estimates them' in err.message
        assert bus.seqs("jnopose") == []

        status = bus.ask(seq_request("jodo", "runs/no_poses.bag", poses="odometry"))
        assert isinstance(status, SourceStatus) and status.frames_total == len(frames), status
        assert wait_for(lambda: bus.ended("jodo"), 120), (bus.seqs("jodo"), source.streams["jodo"].error)
        sent = sorted((f for f in bus.frames if f.job == "jodo"), key=lambda f: f.seq)
        assert [f.seq for f in sent] == list(range(len(frames)))
        poses = [np.asarray(frame_from_message(f).T_map_cam, np.float64) for f in sent]
        assert np.array_equal(poses[0], np.eye(4))            # odometry's first pose: the identity
        for T in poses:                                       # finite rigid transforms
            R = T[:3, :3]
            assert np.isfinite(T).all() and np.array_equal(T[3], [0, 0, 0, 1])
            assert np.allclose(R.T @ R, np.eye(3), atol=1e-5) and np.isclose(np.linalg.det(R), 1.0, atol=1e-5)
        assert len(source.streams["jodo"].poses) == len(frames)   # kept for re-sends
        # the recording has no poses: odometry starts at the identity, not at the recording's
        opened = source._open_sequence(root / "runs" / "no_poses.bag", None, without_poses=True)
        assert opened.metadata["poses"] == "none"
        odometry = odometry_of(with_poses(seq_request("jx", "runs/no_poses.bag", poses="odometry"), opened))
        assert odometry.tracker.first_pose == "identity"
    finally:
        bus.close()
        source.close()

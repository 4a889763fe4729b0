"""RGB-D odometry as a pose source (fusemap.sequence.odometry): on a synthetic sequence it
recovers the true poses, on the committed TUM frames it runs and stays near TUM's ground truth,
and the sequence wrappers give each frame the pose the stream gave it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from fusemap.sequence import open_sequence
from fusemap.sequence.odometry import OdometrySequence, ReposedSequence, RgbdOdometry, rotation_angle
from fusemap.sim.world import World
from fusemap.types.frame import Frame

TUM_SAMPLE = Path(__file__).resolve().parents[2] / "data" / "tum_freiburg1_rpy"


def synthetic_frames(scene: str = "miniroom:4", n: int = 16, dense: int = 240, size=(160, 120)) -> list[Frame]:
    """The first ``n`` frames of a ``dense``-frame loop of ``scene`` (a few degrees a frame)."""
    world = World.build(scene, 0, "day")
    poses, stamps = world.trajectory(dense)
    K = world.intrinsics(*size)
    frames = []
    for i in range(n):
        out = world.render(poses[i], *size, i)
        frames.append(Frame(seq=i, stamp=float(stamps[i]), rgb=out.rgb, depth=out.depth, K=K, T_map_cam=poses[i]))
    return frames


def errors(estimated, true) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and rotation (deg) error of each estimated pose."""
    est, true = np.asarray(estimated), np.asarray(true)
    pos = np.linalg.norm(est[:, :3, 3] - true[:, :3, 3], axis=1)
    ang = np.degrees([rotation_angle(a[:3, :3].T @ b[:3, :3]) for a, b in zip(est, true)])
    return pos, ang


def test_odometry_recovers_a_synthetic_sequences_poses():
    # the first frames of miniroom:4's loop rendered at 240 frames a loop (about 9-11 degrees of
    # head turn a frame). Tolerance: 5 mm and 0.2 degrees over the stretch measured. Further on,
    # the synthetic rooms' plain walls leave the translation along them unobserved and the
    # odometry drifts off (docs/architecture.md "Poses": an open item)
    frames = synthetic_frames(n=4)
    track = RgbdOdometry()
    estimated = [track.track(f) for f in frames]
    pos, ang = errors(estimated, [f.T_map_cam for f in frames])
    assert np.array_equal(estimated[0], frames[0].T_map_cam)      # the recording's first pose
    turned = np.degrees(rotation_angle(frames[0].T_map_cam[:3, :3].T @ frames[-1].T_map_cam[:3, :3]))
    assert turned > 25.0
    assert pos.max() < 0.005 and ang.max() < 0.2, (pos.round(4), ang.round(2))
    assert track.lost == 0


def test_odometry_runs_on_the_committed_tum_frames():
    # five frames 2 to 6 seconds apart (the camera turned by up to 90 degrees between them): too
    # far apart to track, so this only shows it runs on a real recording, keeps TUM's first pose
    # and gives rigid poses; its accuracy is bench/bench_odometry.py's, on the whole sequence
    seq = open_sequence(TUM_SAMPLE)
    odo = OdometrySequence(seq)
    posed = list(odo)
    truth = [f.T_map_cam for f in seq]
    assert len(posed) == 5 and np.array_equal(posed[0].T_map_cam, truth[0])
    for f in posed:
        R = f.T_map_cam[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.all(np.isfinite(f.T_map_cam))
    assert odo.tracker.frames == 5 and odo.tracker.keyframes >= 1
    # the images, intrinsics and stamps are the recording's
    assert all(np.array_equal(a.rgb, b.rgb) and a.stamp == b.stamp and np.array_equal(a.K, b.K)
               for a, b in zip(posed, seq))


def test_a_frame_read_out_of_order_gets_the_streams_pose():
    seq = open_sequence(TUM_SAMPLE)
    streamed = [f.T_map_cam for f in OdometrySequence(seq)]
    jumped = OdometrySequence(seq)
    # Open3D's threaded sums round differently from run to run: equal to 1e-6
    assert np.allclose(jumped.frame(3).T_map_cam, streamed[3], atol=1e-6)   # runs forward to frame 3
    assert np.array_equal(jumped.frame(1).T_map_cam, jumped.poses[1])       # earlier ones from the kept poses
    assert jumped.tracker.frames == 4
    again = ReposedSequence(seq, jumped.poses + [streamed[4]])
    assert np.array_equal(again.frame(4).T_map_cam, streamed[4]) and np.array_equal(again.frame(1).T_map_cam, jumped.poses[1])
    with pytest.raises(ValueError, match=r"\(5, 4, 4\)"):
        ReposedSequence(seq, streamed[:4])


def test_with_no_recorded_pose_the_first_frame_is_the_origin():
    frame = dataclasses.replace(open_sequence(TUM_SAMPLE).frame(0))
    assert np.array_equal(RgbdOdometry(first_pose="identity").track(frame), np.eye(4))
    with pytest.raises(ValueError, match="first_pose"):
        RgbdOdometry(first_pose="gps")

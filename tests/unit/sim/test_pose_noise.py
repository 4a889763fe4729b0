"""The synthetic world's noisy-pose setting: the images stay true, the reported poses drift as
fusemap.sim.pose_noise writes down, the same for the same scene and seed."""

from __future__ import annotations

import numpy as np
import pytest

from fusemap.sim.pose_noise import ROT_VAR_PER_RAD, TRANS_VAR_PER_M, drift_poses, drift_report, exp_se3
from fusemap.sim.world import World


def test_the_reported_poses_are_deterministic_and_start_true():
    world = World.build("miniroom:4", 0, "day")
    true, _ = world.trajectory(60)
    a = world.reported_trajectory(60, "odometry")
    b = World.build("miniroom:4", 0, "day").reported_trajectory(60, "odometry")
    assert np.array_equal(a, b)                                   # bit for bit
    assert np.array_equal(a[0], true[0])                          # the start is exact
    assert not np.allclose(a[1:], true[1:])
    assert np.array_equal(world.reported_trajectory(60, "none"), true)
    other = World.build("miniroom:4", 1, "day")
    assert not np.allclose(other.reported_trajectory(60, "odometry")[1:], a[1:])   # another seed, another walk
    assert np.allclose(np.linalg.det(a[:, :3, :3]), 1.0) and np.allclose(a[:, 3], [0, 0, 0, 1])
    with pytest.raises(ValueError, match="pose noise"):
        world.reported_trajectory(60, "gps")


def test_the_drift_grows_like_the_written_model():
    # a straight drive of 10 m in 100 steps, 200 walks: each axis's error after L metres has a
    # standard deviation of sqrt(TRANS_VAR_PER_M * L); the heading stays exact with no turning
    poses = np.repeat(np.eye(4)[None], 101, axis=0)
    poses[:, 2, 3] = np.linspace(0.0, 10.0, 101)                  # along the camera's optical axis
    rng = np.random.default_rng(0)
    ends = np.stack([drift_poses(poses, rng)[[50, 100], :3, 3] for _ in range(200)])    # (200, 2, 3)
    err = ends - poses[[50, 100], :3, 3]
    for k, L in enumerate((5.0, 10.0)):
        assert np.std(err[:, k], axis=0) == pytest.approx(np.full(3, np.sqrt(TRANS_VAR_PER_M * L)), rel=0.2)
    # turning in place by 2 pi in 64 steps: the heading error's std per axis is sqrt(ROT_VAR_PER_RAD * 2 pi)
    spin = np.stack([exp_se3([0.0, 2 * np.pi * i / 64, 0.0], [0.0, 0.0, 0.0]) for i in range(65)])
    rng = np.random.default_rng(1)
    angles = [drift_report(spin, drift_poses(spin, rng))["final_deg"] for _ in range(200)]
    # the angle of a 3-axis Gaussian rotation error: its RMS is sqrt(3) sigma
    assert np.sqrt(np.mean(np.square(angles))) == pytest.approx(np.degrees(np.sqrt(3 * ROT_VAR_PER_RAD * 2 * np.pi)), rel=0.2)


def test_the_frames_stay_true_and_report_the_drifting_pose():
    world = World.build("miniroom:4", 0, "day")
    clean = list(world.frames(3, 32, 24))
    noisy = list(world.frames(3, 32, 24, pose_noise="odometry"))
    reported = world.reported_trajectory(3, "odometry")
    for c, n, T in zip(clean, noisy, reported):
        assert np.array_equal(c.rgb, n.rgb) and np.array_equal(c.depth, n.depth)
        assert np.array_equal(n.T_map_cam, T)
    assert not np.allclose(noisy[2].T_map_cam, clean[2].T_map_cam)

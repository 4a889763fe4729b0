"""Gravity from the data (fusemap.sequence.gravity): "up" from the depth's horizontal planes and
from an accelerometer, and frames re-expressed in a gravity-aligned map frame."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fusemap.sequence import TumSequence
from fusemap.sequence.base import Sequence
from fusemap.sequence import gravity as g
from fusemap.sim.world import World
from fusemap.types.frame import Frame

Z = np.array([0.0, 0.0, 1.0])
TUM_SAMPLE = Path(__file__).resolve().parents[2] / "data" / "tum_freiburg1_rpy"


def rot(axis, deg) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.radians(deg)
    return np.eye(3) + np.sin(t) * A + (1 - np.cos(t)) * A @ A


def tilt_transform() -> np.ndarray:
    """The world tilted 25° about a horizontal axis after a 70° yaw, and moved."""
    T = np.eye(4)
    T[:3, :3] = rot([0.6, -0.8, 0.0], 25.0) @ rot(Z, 70.0)
    T[:3, 3] = [1.5, -0.7, 0.4]
    return T


def office_stretch(world: World | None = None) -> list[Frame]:
    """Eight frames of a test scene (office:5, variation 5) on one stretch of its trajectory
    (every second of the first 16: the camera's downward pitch does not average out, so the
    cameras' own up is a poor answer), 160x120, kinect look."""
    world = World.build("office:5", 0, None, "kinect") if world is None else world
    poses, stamps = world.trajectory()
    K = world.intrinsics(160, 120)
    out = []
    for i in range(0, 16, 2):
        r = world.render(poses[i], 160, 120, int(i))
        out.append(Frame(int(i), float(stamps[i]), r.rgb, r.depth, K, poses[i]))
    return out


@pytest.fixture(scope="module")
def synthetic_frames():
    return office_stretch()


def test_tilted_synthetic_sequence_recovered_within_2_degrees(synthetic_frames):
    T = tilt_transform()
    tilted = [replace(f, T_map_cam=T @ f.T_map_cam) for f in synthetic_frames]
    true_up = T[:3, :3] @ Z
    assert g.angle_deg(g.camera_up_prior([f.T_map_cam for f in tilted]), true_up) > 5.0
    est = g.estimate_up(tilted, method="planes")
    assert est.method == "planes"
    assert g.angle_deg(est.up, true_up) < 2.0
    aligned = list(g.gravity_aligned(tilted, method="planes"))
    assert [f.seq for f in aligned] == [f.seq for f in synthetic_frames]
    R = est.rotation
    for a, t, f in zip(aligned, tilted, synthetic_frames):
        np.testing.assert_allclose(a.T_map_cam[:3, 3], R @ t.T_map_cam[:3, 3])  # origin kept
        assert a.depth is t.depth
        # the world's up comes out as +z: the aligned pose differs from the untilted one by a
        # rotation about z (yaw) only, and a translation
        D = a.T_map_cam[:3, :3] @ f.T_map_cam[:3, :3].T
        assert g.angle_deg(D @ Z, Z) < 2.0


def test_stream_is_buffered_for_the_estimate_and_read_once(synthetic_frames):
    T = tilt_transform()
    reads = []

    def stream():
        for f in synthetic_frames:
            reads.append(f.seq)
            yield replace(f, T_map_cam=T @ f.T_map_cam)

    out = list(g.gravity_aligned(stream(), method="planes", max_frames=5))
    assert [f.seq for f in out] == [f.seq for f in synthetic_frames]
    assert reads == [f.seq for f in synthetic_frames]
    for a, f in zip(out, synthetic_frames):
        D = a.T_map_cam[:3, :3] @ f.T_map_cam[:3, :3].T
        assert g.angle_deg(D @ Z, Z) < 2.0


def test_accelerometer_in_kinect_axes_gives_up(synthetic_frames, tmp_path):
    """Readings of a still Kinect (1 g along up, in its accelerometer's axes) written as TUM's
    accelerometer.txt, one every 10 ms with a 30 ms ramp of shaking (rejected: not 1 g)."""
    T = tilt_transform()
    tilted = [replace(f, T_map_cam=T @ f.T_map_cam, stamp=float(k)) for k, f in enumerate(synthetic_frames)]
    true_up = T[:3, :3] @ Z
    lines = ["# accelerometer data", "# timestamp ax ay az"]
    for f in tilted:
        up_cam = f.T_map_cam[:3, :3].T @ true_up
        a = g.KINECT_ACCEL_TO_CAMERA.T @ (g.G * up_cam)
        for dt in (-0.01, 0.0, 0.01):
            lines.append(f"{f.stamp + dt:.6f} {a[0]:.6f} {a[1]:.6f} {a[2]:.6f}")
        lines.append(f"{f.stamp + 0.02:.6f} {3 * a[0]:.6f} {3 * a[1]:.6f} {3 * a[2]:.6f}")
    path = tmp_path / "accelerometer.txt"
    path.write_text("\n".join(lines) + "\n")
    stamps, acc = g.read_accelerometer(path)
    assert acc.shape == (4 * len(tilted), 3)
    est = g.estimate_up(tilted, method="imu", accelerometer=path)
    assert est.method == "imu" and est.support == len(tilted)
    assert g.angle_deg(est.up, true_up) < 0.01


def test_tum_sample_desk_comes_out_horizontal():
    """The five committed fr1_rpy frames: after alignment the desk (the largest horizontal
    plane, fitted to its points) is within 2.5° of horizontal (1.4° measured; 2.0° before
    alignment: fr1's unrectified lens bends the depth, and five frames average little of it out)."""
    seq = TumSequence(TUM_SAMPLE)
    est = g.estimate_up(seq, method="planes")
    assert est.support > 5000
    aligned = list(g.gravity_aligned(seq, estimate=est))
    assert len(aligned) == len(seq) == 5
    planes = g.horizontal_planes(aligned)
    assert planes, "no horizontal plane found in the sample"
    height, normal, count = planes[0]
    assert count > 10000
    assert 0.7 < height < 0.9                  # the desk, not the floor
    assert g.angle_deg(normal, Z) < 2.5


def test_frames_without_valid_depth_give_a_clear_error(synthetic_frames):
    empty = [replace(f, depth=np.zeros_like(f.depth)) for f in synthetic_frames[:3]]
    with pytest.raises(g.GravityError, match="none of the 3 frames has valid depth"):
        g.estimate_up(empty, method="planes")
    with pytest.raises(g.GravityError, match="none of the 3 frames has valid depth"):
        list(g.gravity_aligned(iter(empty)))
    with pytest.raises(g.GravityError, match="needs accelerometer samples"):
        g.estimate_up(empty, method="imu")
    with pytest.raises(g.GravityError, match="no frames"):
        g.estimate_up([], method="planes")
    with pytest.raises(ValueError, match="method must be one of"):
        g.estimate_up(synthetic_frames, method="gyro")


def test_malformed_accelerometer_file_names_the_line(tmp_path):
    p = tmp_path / "accelerometer.txt"
    p.write_text("# timestamp ax ay az\n1.0 0 9.8 0\n2.0 0 9.8\n")
    with pytest.raises(g.GravityError, match=r"accelerometer.txt:3: expected 'timestamp ax ay az'"):
        g.read_accelerometer(p)


def test_rotation_to_z_is_the_smallest_rotation():
    for up in ([0.1, -0.2, 0.97], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]):
        u = np.asarray(up) / np.linalg.norm(up)
        R = g.rotation_to_z(u)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ u, Z, atol=1e-12)
        if abs(u[2]) < 1:                      # the axis is horizontal: no yaw added
            axis = np.cross(u, Z)
            np.testing.assert_allclose(R @ axis, axis, atol=1e-12)


# -- a sequence in the aligned frame (how the source service applies options.gravity) -----------


class _Listed(Sequence):
    """Frames in memory as a Sequence, counting the reads of each position."""

    def __init__(self, frames, path, ground_truth=None):
        f = frames[0]
        super().__init__(path, "listed", f.width, f.height, f.K)
        self.frames, self.reads = frames, []
        self._ground_truth, self._ground_truth_loaded = ground_truth, True

    def __len__(self):
        return len(self.frames)

    def _read_frame(self, i):
        self.reads.append(i)
        return self.frames[i]


def test_aligned_sequence_gives_a_frame_read_again_the_same_pose(synthetic_frames, tmp_path):
    T = tilt_transform()
    tilted = [replace(f, T_map_cam=T @ f.T_map_cam) for f in synthetic_frames]
    gt = {"objects": [{"class": "chair", "centroid": [1.0, 2.0, 0.5], "extent": [0.5, 0.5, 1.0]}], "class_list": []}
    inner = _Listed(tilted, tmp_path, gt)
    est = g.estimate_sequence_up(inner, "planes")
    seq = g.AlignedSequence(inner, est)
    assert len(seq) == len(inner) and seq.estimate is est
    first = list(seq)
    again = seq.frame(3)
    assert np.array_equal(again.T_map_cam, first[3].T_map_cam) and again.depth is tilted[3].depth
    np.testing.assert_allclose(first[3].T_map_cam[:3, :], np.c_[est.rotation, np.zeros(3)] @ tilted[3].T_map_cam)
    for a, f in zip(first, synthetic_frames):              # z is the world's up again
        assert g.angle_deg(a.T_map_cam[:3, :3] @ f.T_map_cam[:3, :3].T @ Z, Z) < 2.0
    (obj,) = seq.ground_truth["objects"]
    np.testing.assert_allclose(obj["centroid"], est.rotation @ [1.0, 2.0, 0.5], atol=1e-6)
    assert obj["extent"] == [0.5, 0.5, 1.0] and inner.ground_truth["objects"][0]["centroid"] == [1.0, 2.0, 0.5]


def test_estimate_from_a_sequences_first_frames_reads_only_those(synthetic_frames, tmp_path):
    inner = _Listed(synthetic_frames, tmp_path)
    first = g.estimate_sequence_up(inner, "planes", first=True, max_frames=5)
    assert inner.reads == [0, 1, 2, 3, 4]
    inner.reads.clear()
    spread = g.estimate_sequence_up(inner, "planes", max_frames=5)
    assert inner.reads == [0, 2, 4, 5, 7]                  # spread over the sequence
    assert g.angle_deg(first.up, Z) < 2.0 and g.angle_deg(spread.up, Z) < 2.0


def test_a_sequences_estimate_reads_no_accelerometer_file_it_was_not_given(synthetic_frames, tmp_path):
    (tmp_path / "accelerometer.txt").write_text("not a reading\n")     # estimate_up would read it
    inner = _Listed([replace(f, depth=np.zeros_like(f.depth)) for f in synthetic_frames[:2]], tmp_path)
    with pytest.raises(g.GravityError, match="needs accelerometer samples"):
        g.estimate_sequence_up(inner, "imu")
    with pytest.raises(g.GravityError, match="none of the 2 frames has valid depth"):
        g.estimate_sequence_up(inner, "auto")
    with pytest.raises(g.GravityError, match="accelerometer.txt:1"):
        g.estimate_up(inner, "imu")

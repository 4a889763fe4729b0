"""TUM RGB-D layout: rgb/depth/groundtruth association by timestamp, quaternion poses."""

from __future__ import annotations

import numpy as np
import pytest

from fusemap.ops.geometry import intrinsics
from fusemap.sequence import TUM_CAMERAS, SequenceError, TumSequence, open_sequence
from fusemap.sequence.images import write_gray16, write_rgb
from fusemap.sequence.tum import associate, camera_from_name, quaternion_pose

W, H = 16, 12
T0 = 1305031102.175304


def rodrigues(axis, angle) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * A + (1 - np.cos(angle)) * A @ A


def gt_pose(t: float) -> tuple[np.ndarray, list[float]]:
    """The true pose at time t and its TUM line values (tx ty tz qx qy qz qw)."""
    axis = np.array([0.3, -0.5, 0.8])
    axis /= np.linalg.norm(axis)
    angle = 0.2 + 0.5 * (t - T0)
    T = np.eye(4)
    T[:3, :3] = rodrigues(axis, angle)
    T[:3, 3] = [0.1 * (t - T0), 1.0, -0.3]
    q = list(axis * np.sin(angle / 2)) + [np.cos(angle / 2)]
    return T, list(T[:3, 3]) + q


def make_tum(root, n=10):
    """rgb at 30 Hz; depth a few ms off (one missing, one far); groundtruth at 100 Hz, offset."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_stamps = T0 + np.arange(n) / 30.0
    rgb_lines = ["# color images", "# timestamp filename"]
    depth_lines = ["# depth maps"]
    expected = []  # (rgb stamp, depth value in metres, gt stamp)
    gt_stamps = T0 - 0.05 + 0.003 + np.arange(int(n / 30 * 100) + 20) / 100.0
    gt_stamps = np.array([float(f"{g:.4f}") for g in gt_stamps])  # as the file will say
    for k, t in enumerate(rgb_stamps):
        name = f"rgb/{t:.6f}.png"
        write_rgb(root / name, np.full((H, W, 3), 10 * k, np.uint8))
        rgb_lines.append(f"{t:.6f} {name}")
        if k == 4:
            continue  # no depth for this one: dropped
        dt = (0.009, -0.004, 0.011, 0.006)[k % 4] if k != 6 else 0.05  # k=6: too far, dropped
        td = t + dt
        dname = f"depth/{td:.6f}.png"
        write_gray16(root / dname, np.full((H, W), 1000 + 500 * k, np.uint16))
        depth_lines.append(f"{td:.6f} {dname}")
        if k != 6:
            g = gt_stamps[np.argmin(np.abs(gt_stamps - float(f"{t:.6f}")))]
            expected.append((float(f"{t:.6f}"), (1000 + 500 * k) / 5000.0, g, 10 * k))
    depth_lines.insert(3, f"{T0 - 1:.6f} depth/orphan.png")  # no rgb near it: never used
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    gt_lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for g in gt_stamps:
        gt_lines.append(" ".join([f"{g:.4f}"] + [f"{v:.9f}" for v in gt_pose(g)[1]]))
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return expected


def test_tum_association_poses_and_intrinsics(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg2_desk"
    expected = make_tum(root)
    seq = open_sequence(root)
    assert isinstance(seq, TumSequence) and seq.layout == "tum" and seq.camera == "freiburg2"
    assert np.array_equal(seq.K, TUM_CAMERAS["freiburg2"])
    assert (seq.width, seq.height) == (W, H) and len(seq) == len(expected) == 8
    assert seq.dropped == 2
    for i, (f, (t, d, g, colour)) in enumerate(zip(seq, expected)):
        assert f.seq == i and f.stamp == t
        assert np.allclose(f.depth, d) and f.depth.dtype == np.float32  # the right depth image
        assert np.all(f.rgb == colour)
        T_true, _ = gt_pose(g)
        assert np.allclose(f.T_map_cam, T_true, atol=1e-7)  # the nearest ground-truth pose
        assert np.array_equal(f.K, TUM_CAMERAS["freiburg2"])


def test_tum_intrinsics_choice(tmp_path):
    root = tmp_path / "my_recording"
    make_tum(root, n=3)
    with pytest.raises(SequenceError, match="camera=") as e:
        open_sequence(root)
    assert "my_recording" in str(e.value)
    assert np.array_equal(open_sequence(root, camera="freiburg3").K, TUM_CAMERAS["freiburg3"])
    K = intrinsics(10, 11, 7.5, 5.5)
    assert np.array_equal(open_sequence(root, intrinsics=K).K, K)
    with pytest.raises(SequenceError, match="bad intrinsics"):
        open_sequence(root, intrinsics=np.zeros((3, 3)))
    with pytest.raises(SequenceError, match="unknown TUM camera"):
        open_sequence(root, camera="kinect9")
    assert camera_from_name("rgbd_dataset_freiburg1_xyz") == "freiburg1"
    assert camera_from_name("fr3_office") == "freiburg3"
    assert camera_from_name("fr12") is None


def test_associate_is_greedy_closest_first_and_one_to_one():
    assert associate([0.0, 0.01], [0.006]) == [(1, 0)]
    assert associate([0.0, 1.0, 2.0], [2.001, 0.015, 5.0]) == [(0, 1), (2, 0)]
    assert associate([0.0], [0.02]) == []  # strictly closer than max_difference
    assert associate([1.0], [0.5], offset=0.5) == [(0, 0)]


def test_quaternion_convention_and_normalisation():
    R = rodrigues([0, 0, 1], np.pi / 2)
    T = quaternion_pose([1, 2, 3], [0, 0, 2 * np.sin(np.pi / 4), 2 * np.cos(np.pi / 4)], None)
    assert np.allclose(T[:3, :3], R) and np.allclose(T[:3, 3], [1, 2, 3])
    with pytest.raises(SequenceError, match="zero"):
        quaternion_pose([0, 0, 0], [0, 0, 0, 0], None)


@pytest.mark.parametrize("damage, where, message", [
    (lambda r: (r / "groundtruth.txt").write_text("# nothing\n"), "groundtruth.txt", "nothing"),
    (lambda r: (r / "groundtruth.txt").write_text("# h\n1 2 3\n"), "groundtruth.txt:2",
     "8 columns"),
    (lambda r: (r / "rgb.txt").write_text("x rgb/a.png\n"), "rgb.txt:1", "timestamp"),
    (lambda r: (r / "groundtruth.txt").write_text(f"# h\n{T0:.4f} 0 0 0 0 0 0 0\n"),
     "groundtruth.txt:2", "quaternion is zero"),
    (lambda r: (r / "groundtruth.txt").write_text(f"{T0:.4f} 0 0 0 0 0 nan 1\n"),
     "groundtruth.txt:1", "not finite"),
    (lambda r: (r / "depth.txt").write_text(f"{T0:.6f} /etc/passwd\n"), "depth.txt:1",
     "inside"),
    (lambda r: (r / "depth.txt").unlink(), "depth.txt", "missing"),
    (lambda r: next((r / "rgb").iterdir()).unlink(), ".png", "rgb image is missing"),
])
def test_broken_tum_folder(tmp_path, damage, where, message):
    root = tmp_path / "rgbd_dataset_freiburg1_x"
    make_tum(root, n=4)
    damage(root)
    with pytest.raises(SequenceError, match=message) as e:
        open_sequence(root)
    assert where in str(e.value)


def test_no_association_is_an_error(tmp_path):
    root = tmp_path / "fr1_far"
    make_tum(root, n=3)
    (root / "groundtruth.txt").write_text(f"{T0 + 100:.4f} 0 0 0 0 0 0 1\n")
    with pytest.raises(SequenceError, match="no rgb frame"):
        open_sequence(root)


def test_a_folder_without_groundtruth_is_refused_unless_poses_are_not_required(tmp_path):
    """The TUM sample without groundtruth.txt: refused naming options.poses; with
    poses_required=False (options.poses "odometry") every frame opens at the identity."""
    import shutil
    from pathlib import Path

    sample = Path(__file__).resolve().parents[2] / "data" / "tum_freiburg1_rpy"
    root = tmp_path / "tum_freiburg1_rpy"
    shutil.copytree(sample, root)
    (root / "groundtruth.txt").unlink()
    with pytest.raises(SequenceError, match=r'groundtruth.txt: file is missing.*options.poses: "odometry"'):
        open_sequence(root)
    posed = TumSequence(sample)
    seq = open_sequence(root, poses_required=False)
    assert seq.metadata["poses"] == "none" and "poses" not in posed.metadata
    assert (len(seq), seq.dropped) == (len(posed), posed.dropped) == (5, 0)   # every sample frame has a pose
    frames = list(seq)
    assert all(np.array_equal(f.T_map_cam, np.eye(4)) for f in frames)
    by_stamp = {f.stamp: f for f in frames}
    for f in posed:                                # the same images, only the poses are gone
        assert np.array_equal(by_stamp[f.stamp].rgb, f.rgb) and np.array_equal(by_stamp[f.stamp].depth, f.depth)
    # a folder that has groundtruth.txt keeps its poses whatever poses_required says
    assert np.array_equal(open_sequence(sample, poses_required=False)[0].T_map_cam, posed[0].T_map_cam)

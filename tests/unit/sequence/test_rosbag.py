"""ROS bags as sequences: bags written with rosbags' own writers (ROS 1, ROS 2 SQLite 3 and MCAP)
from the committed TUM sample and from a synthetic scene read back frame for frame, and map for
map as the folders they were written from; one test per refusal."""

from __future__ import annotations

import dataclasses
import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

rosbags = pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402

from fusemap.cli.sequence import main as sequence_cli  # noqa: E402
from fusemap.sequence import (  # noqa: E402
    OutsideRoot, RosbagSequence, SequenceError, SequenceWriter, TumSequence, detect_layout, open_sequence,
)
from fusemap.sequence.images import read_rgb, write_rgb  # noqa: E402
from fusemap.sequence.rosbag import PoseTrack  # noqa: E402
from fusemap.types.units import depth_to_units  # noqa: E402
from tests.ros_messages import (  # noqa: E402
    CAMERA_INFO, COMPRESSED, IMAGE, ODOMETRY, POSE_STAMPED, TF2, Messages, compressed_depth, inverse_depth, rvl,
)

TUM_SAMPLE = Path(__file__).resolve().parents[2] / "data" / "tum_freiburg1_rpy"
ROS1 = get_typestore(Stores.ROS1_NOETIC)
ROS2 = get_typestore(Stores.ROS2_HUMBLE)
#: ROS 1's tf message, as TUM's bags carry it (rosbags' noetic store has no tf messages)
TF1 = "tf/msg/tfMessage"
ROS1.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF1))
EPOCH = 1718000000.0
#: the optical frame in the camera link (REP 103): z forward = link x, x right = link -y
R_LINK_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


# -- writing bags ---------------------------------------------------------------------------------


class Bag:
    """A bag being written: ROS 1 (``path`` ends in .bag) or ROS 2 (``storage`` sqlite3 or mcap)."""

    def __init__(self, path: Path, storage: str = "sqlite3", lz4: bool = False):
        self.ros1 = path.suffix == ".bag"
        self.ts = ROS1 if self.ros1 else ROS2
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.writer = Writer1(path) if self.ros1 else Writer2(path, version=8, storage_plugin=plugin)
        self.m = Messages(self.ts, self.ros1)
        self.connections = {}
        if lz4:                                   # ROS 1's compressed chunks
            self.writer.set_compression(Writer1.CompressionFormat.LZ4)

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()

    def write(self, topic: str, msgtype: str, msg, stamp: float) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)
        data = self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)
        self.writer.write(self.connections[topic], int(round(stamp * 1e9)), data)

    def image(self, topic: str, stamp: float, frame_id: str, pixels: np.ndarray, encoding: str) -> None:
        self.write(topic, IMAGE, self.m.image(stamp, frame_id, pixels, encoding), stamp)

    def compressed(self, topic: str, stamp: float, frame_id: str, data: bytes, fmt: str) -> None:
        self.write(topic, COMPRESSED, self.m.compressed(stamp, frame_id, data, fmt), stamp)

    def camera_info(self, topic: str, stamp: float, frame_id: str, K, width: int, height: int) -> None:
        self.write(topic, CAMERA_INFO, self.m.camera_info(stamp, frame_id, K, width, height), stamp)

    def pose_stamped(self, topic: str, stamp: float, frame_id: str, T) -> None:
        self.write(topic, POSE_STAMPED, self.m.pose_stamped(stamp, frame_id, T), stamp)

    def odometry(self, topic: str, stamp: float, frame_id: str, child: str, T) -> None:
        self.write(topic, ODOMETRY, self.m.odometry(stamp, frame_id, child, T), stamp)

    def tf(self, topic: str, stamp: float, edges) -> None:
        """``edges``: (parent, child, T_parent_child) triples, one TFMessage."""
        msgtype = TF1 if self.ros1 else TF2
        self.write(topic, msgtype, self.m.tf(stamp, edges, msgtype), stamp)


def link_optical() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R_LINK_OPTICAL
    T[:3, 3] = [0.0, -0.045, 0.0]
    return T


def write_tum_layout(path: Path, frames, K, width, height, lz4=False) -> Path:
    """TUM's ROS 1 bag layout: rgb8 colour, 32FC1 depth (metres), the colour CameraInfo, and /tf
    with /world -> /openni_camera (the motion capture) -> /openni_rgb_optical_frame (fixed)."""
    opt = link_optical()
    with Bag(path, lz4=lz4) as bag:
        for f in frames:
            bag.camera_info("/camera/rgb/camera_info", f.stamp, "/openni_rgb_optical_frame", K, width, height)
            bag.camera_info("/camera/depth/camera_info", f.stamp, "/openni_depth_optical_frame", K, width, height)
            bag.tf("/tf", f.stamp, [("/world", "/openni_camera", f.T_map_cam @ np.linalg.inv(opt)),
                                    ("/openni_camera", "/openni_rgb_optical_frame", opt)])
            bag.image("/camera/rgb/image_color", f.stamp, "/openni_rgb_optical_frame", f.rgb, "rgb8")
            bag.image("/camera/depth/image", f.stamp + 0.004, "/openni_rgb_optical_frame",
                      f.depth.astype(np.float32), "32FC1")
    return path


def write_posed(path: Path, frames, K, width, height, storage="sqlite3", encoding="rgb8", skip=(),
                compressed=None) -> Path:
    """A robot-style bag: colour, 16UC1 depth (mm), CameraInfo, PoseStamped on /camera/pose;
    ``skip`` leaves kinds out ("info", "pose"); ``compressed`` (16UC1 or 32FC1, then png or rvl):
    the depth as compressedDepth of that encoding, on the image topic's /compressedDepth."""
    with Bag(path, storage) as bag:
        for f in frames:
            if "info" not in skip:
                bag.camera_info("/camera/color/camera_info", f.stamp, "camera_color_optical_frame", K, width, height)
            if "pose" not in skip:
                bag.pose_stamped("/camera/pose", f.stamp - 0.001, "map", f.T_map_cam)
                bag.pose_stamped("/camera/pose", f.stamp + 0.001, "map", f.T_map_cam)
            rgb = f.rgb[:, :, ::-1] if encoding == "bgr8" else f.rgb
            bag.image("/camera/color/image_raw", f.stamp, "camera_color_optical_frame", rgb, encoding)
            if compressed:
                depth_encoding, _, codec = compressed.partition(" ")
                data, fmt = compressed_depth(depth_to_units(f.depth, 1000.0) if depth_encoding == "16UC1" else f.depth,
                                             depth_encoding, codec or "png")
                bag.compressed("/camera/aligned_depth_to_color/image_raw/compressedDepth", f.stamp - 0.003,
                               "camera_color_optical_frame", data, fmt)
            else:
                bag.image("/camera/aligned_depth_to_color/image_raw", f.stamp - 0.003, "camera_color_optical_frame",
                          depth_to_units(f.depth, 1000.0), "16UC1")
    return path


# -- sources --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tum():
    seq = TumSequence(TUM_SAMPLE)
    return seq, list(seq)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """A miniroom rendered at 64x48, written as a native folder (depth in mm) and read back; its
    clock moved to 2024 (a bag's times are unsigned)."""
    from fusemap.sim.world import World

    folder = tmp_path_factory.mktemp("sim") / "miniroom"
    frames = [dataclasses.replace(f, stamp=EPOCH + f.stamp)
              for f in World.build("miniroom:1", 0, "day").frames(6, 64, 48)]
    with SequenceWriter(folder, frames[0].K, 64, 48, name="miniroom") as writer:
        for f in frames:
            writer.write(f)
    seq = open_sequence(folder)
    return seq, list(seq)


def same_frames(got, want, depth_atol=0.0):
    assert len(got) == len(want)
    for a, b in zip(got, want):
        assert a.seq == b.seq and abs(a.stamp - b.stamp) < 1e-6
        assert a.rgb.dtype == np.uint8 and np.array_equal(a.rgb, b.rgb)
        assert a.depth.dtype == np.float32 and a.depth.shape == b.depth.shape
        assert np.abs(a.depth - b.depth).max() <= depth_atol
        assert np.allclose(a.K, b.K, atol=1e-9, rtol=0)
        assert np.allclose(a.T_map_cam, b.T_map_cam, atol=1e-6, rtol=0)


# -- reading back ---------------------------------------------------------------------------------


def test_the_tum_sample_as_tums_ros1_bag_reads_back_its_frames(tum, tmp_path):
    seq, frames = tum
    bag = write_tum_layout(tmp_path / "rgbd_dataset_freiburg1_rpy.bag", frames, seq.K, seq.width, seq.height)
    assert detect_layout(bag) == "rosbag"
    read = open_sequence(bag)
    assert isinstance(read, RosbagSequence) and read.layout == "rosbag"
    assert (read.name, read.width, read.height, len(read), read.dropped) == \
        ("rgbd_dataset_freiburg1_rpy", 640, 480, 5, 0)
    assert read.topics == {"rgb": "/camera/rgb/image_color", "depth": "/camera/depth/image",
                           "info": "/camera/rgb/camera_info", "pose": "/tf"}
    assert (read.metadata["world_frame"], read.metadata["camera_frame"]) == ("world", "openni_rgb_optical_frame")
    same_frames(list(read), frames)               # 32FC1 metres: exactly the folder's depth
    assert np.array_equal(read.K, seq.K)
    same_frames([read[3]], [frames[3]])          # any frame by position


@pytest.mark.parametrize("storage,encoding", [("sqlite3", "rgb8"), ("mcap", "bgr8")])
def test_a_synthetic_scene_as_a_ros2_bag_reads_back_its_frames(synthetic, tmp_path, storage, encoding):
    seq, frames = synthetic
    bag = write_posed(tmp_path / "run", frames, seq.K, 64, 48, storage=storage, encoding=encoding)
    assert detect_layout(bag) == "rosbag"
    read = open_sequence(bag / "metadata.yaml")
    assert (read.width, read.height, len(read), read.metadata["ros"]) == (64, 48, 6, 2)
    assert read.topics["pose"] == "/camera/pose" and read.topics["depth"] == "/camera/aligned_depth_to_color/image_raw"
    same_frames(list(read), frames, depth_atol=0.0)     # the folder holds mm too: the same mm
    alone = bag / ("run.mcap" if storage == "mcap" else "run.db3")    # the storage file without metadata.yaml
    assert detect_layout(alone) == "rosbag"
    same_frames(list(open_sequence(alone)), frames)
    read.close()
    with pytest.raises(SequenceError, match="closed"):
        read[0]


@pytest.mark.parametrize("codec", ["png", "jpeg"])
def test_compressed_colour_is_decoded_as_a_folders_image_file(synthetic, tmp_path, codec):
    seq, frames = synthetic
    files = []
    for f in frames:
        files.append(tmp_path / f"{f.seq}.{'png' if codec == 'png' else 'jpg'}")
        write_rgb(files[-1], f.rgb)
    path = tmp_path / "compressed"
    with Bag(path) as bag:
        bag.camera_info("/camera/color/camera_info", frames[0].stamp, "cam", seq.K, 64, 48)
        for f, file in zip(frames, files):
            bag.pose_stamped("/camera/pose", f.stamp, "map", f.T_map_cam)
            bag.compressed("/camera/color/image_raw/compressed", f.stamp, "cam", file.read_bytes(),
                           f"rgb8; {codec} compressed bgr8")
            bag.image("/camera/depth/image_raw", f.stamp, "cam", depth_to_units(f.depth, 1000.0), "16UC1")
    read = open_sequence(path)
    assert read.topics["rgb"] == "/camera/color/image_raw/compressed" and len(read) == len(frames)
    for got, file in zip(read, files):
        assert np.array_equal(got.rgb, read_rgb(file))       # png: the frame's pixels exactly
    if codec == "png":
        same_frames(list(read), frames)


@pytest.mark.parametrize("encoding,codec", [("16UC1", "png"), ("32FC1", "png"), ("16UC1", "rvl"), ("32FC1", "rvl")])
def test_compressed_depth_reads_back_the_depth_of_plain_images(synthetic, tmp_path, encoding, codec):
    seq, frames = synthetic
    plain = list(open_sequence(write_posed(tmp_path / "plain", frames, seq.K, 64, 48)))
    read = open_sequence(write_posed(tmp_path / "cd", frames, seq.K, 64, 48, compressed=f"{encoding} {codec}"))
    assert read.topics["depth"] == "/camera/aligned_depth_to_color/image_raw/compressedDepth"    # detected
    got = list(read)
    if encoding == "16UC1":                      # millimetres in the PNG: the plain images' depth exactly
        same_frames(got, plain)
        same_frames(got, frames)
        return
    for g, p, f in zip(got, plain, frames):     # quantised inverse depth: depth = A / (v - B)
        v, a, b = inverse_depth(f.depth)
        want = np.where(v > 0, np.float32(a) / (v.astype(np.float32) - np.float32(b)), 0)
        assert np.allclose(g.depth, want, atol=1e-6, rtol=0)
        # within one quantisation step, d^2 / A, of the source depth; where it had none, none
        assert np.all(np.abs(g.depth - f.depth) <= f.depth ** 2 / a + 1e-6)
        assert np.array_equal(g.depth > 0, f.depth > 0) and (f.depth > 0).any()
        same_frames([dataclasses.replace(g, depth=p.depth)], [p])     # all else: the plain bag's


def test_the_map_from_compressed_depth_is_the_map_from_plain_images(synthetic, tmp_path, pipeline):
    seq, frames = synthetic
    plain = write_posed(tmp_path / "plain", frames, seq.K, 64, 48)
    same_map(pipeline(open_sequence(write_posed(tmp_path / "cd", frames, seq.K, 64, 48, compressed="16UC1"))),
             pipeline(open_sequence(plain)))


def bad_depth_bag(path: Path, seq, frames, data: bytes, fmt: str = "16UC1; compressedDepth") -> Path:
    """Two frames whose second depth message is ``data`` in ``fmt``."""
    with Bag(path) as bag:
        bag.camera_info("/cam/camera_info", frames[0].stamp, "cam", seq.K, 64, 48)
        for f in frames[:2]:
            bag.pose_stamped("/pose", f.stamp, "map", f.T_map_cam)
            bag.image("/cam/image", f.stamp, "cam", f.rgb, "rgb8")
            good, good_fmt = compressed_depth(depth_to_units(f.depth, 1000.0), "16UC1")
            bag.compressed("/depth/compressedDepth", f.stamp, "cam", good if f.seq == 0 else data,
                           good_fmt if f.seq == 0 else fmt)
    return path


def test_a_malformed_compressed_depth_message_is_named_by_topic_and_index(synthetic, tmp_path):
    seq, frames = synthetic
    good, _ = compressed_depth(depth_to_units(frames[1].depth, 1000.0), "16UC1")
    cases = [(b"\x00" * 5, "16UC1; compressedDepth", r"message 1 holds 5 bytes, too few for compressedDepth's 12-byte"),
             (good[:12] + b"GIF89a" + good[18:], "16UC1; compressedDepth", r"message 1 has format .* but holds no PNG"),
             (good[:12] + b"\x01", "16UC1; compressedDepth rvl", r"message 1 holds 1 bytes after its header, too "
                                                                  r"few for RVL's width and height"),
             (good[:12] + rvl(np.zeros((0, 5), np.uint16)), "16UC1; compressedDepth rvl",
              r"message 1 holds an RVL image of 5x0: 1 to \d+ pixels"),
             (good, "16UC1; compressedDepth zstd", r"message 1 has format .*: compressedDepth zstd is not supported"),
             (good, "8UC3; compressedDepth", r"message 1 has format .*compressedDepth of '8UC3'; one of 16UC1, 32FC1")]
    for k, (data, fmt, match) in enumerate(cases):
        bag = bad_depth_bag(tmp_path / f"bad{k}.bag", seq, frames, data, fmt)
        with pytest.raises(SequenceError, match="topic /depth/compressedDepth: " + match):
            open_sequence(bag)
    # a PNG whose header reads and whose image data does not: found when its frame is read
    corrupt = good[:60] + bytes(len(good) - 72) + good[-12:]
    read = open_sequence(bad_depth_bag(tmp_path / "corrupt.bag", seq, frames, corrupt))
    same_frames([read[0]], [frames[0]])
    with pytest.raises(SequenceError, match=r"topic /depth/compressedDepth: message 1 \(frame 1\) holds a bad "
                                            r"compressedDepth PNG"):
        read[1]
    # an RVL stream cut short, or whose runs overrun its pixels
    cut = good[:12] + rvl(depth_to_units(frames[1].depth, 1000.0))[:200]
    read = open_sequence(bad_depth_bag(tmp_path / "cut.bag", seq, frames, cut, "16UC1; compressedDepth rvl"))
    with pytest.raises(SequenceError, match=r"message 1 \(frame 1\) holds an RVL stream that ends after \d+ of "
                                            r"3072 pixels"):
        read[1]
    over = good[:12] + struct.pack("<II", 64, 48) + rvl(np.zeros((1, 4000), np.uint16))[8:]
    read = open_sequence(bad_depth_bag(tmp_path / "over.bag", seq, frames, over, "16UC1; compressedDepth rvl"))
    with pytest.raises(SequenceError, match=r"message 1 \(frame 1\) holds an RVL stream whose runs overrun its "
                                            r"3072 pixels"):
        read[1]


def mounted_bag(path: Path, seq, frames, pose="odometry", static=True, mount_frame="base_link") -> Path:
    """Odometry (or PoseStamped) of base_link in odom and tf's base_link -> camera_optical (on
    /tf_static, or on /tf where ``static`` is False); the images in camera_optical."""
    mount = link_optical()
    with Bag(path) as bag:
        bag.camera_info("/camera/camera_info", frames[0].stamp, "camera_optical", seq.K, 64, 48)
        bag.tf("/tf_static" if static else "/tf", frames[0].stamp, [(mount_frame, "camera_optical", mount)])
        for f in frames:
            T_base = f.T_map_cam @ np.linalg.inv(mount)
            if pose == "odometry":
                bag.odometry("/odom", f.stamp, "odom", "base_link", T_base)
            else:
                bag.pose_stamped("/base_pose", f.stamp, "odom", T_base)
            if not static:
                bag.tf("/tf", f.stamp, [(mount_frame, "camera_optical", mount)])
            bag.image("/camera/image", f.stamp, "camera_optical", f.rgb, "rgb8")
            bag.image("/camera/depth", f.stamp, "camera_optical", depth_to_units(f.depth, 1000.0), "16UC1")
    return path


@pytest.mark.parametrize("name,static", [("odom.bag", True), ("odom_ros2", True), ("odom_tf", False)])
def test_an_odometry_of_the_base_is_composed_with_tf_to_the_camera(synthetic, tmp_path, name, static):
    seq, frames = synthetic
    direct = write_posed(tmp_path / "direct", frames, seq.K, 64, 48)
    read = open_sequence(mounted_bag(tmp_path / name, seq, frames, static=static))
    assert read.topics["pose"] == "/odom"
    assert (read.metadata["pose_frame"], read.metadata["camera_frame"]) == ("base_link", "camera_optical")
    same_frames(list(read), list(open_sequence(direct)))          # T_map_cam = T_map_base @ T_base_cam
    same_frames(list(read), frames)


def test_a_pose_stamped_of_the_base_takes_pose_frame(synthetic, tmp_path):
    seq, frames = synthetic
    bag = mounted_bag(tmp_path / "base.bag", seq, frames, pose="pose_stamped")
    same_frames(list(open_sequence(bag, pose_frame="base_link")), frames)
    as_camera = open_sequence(bag)            # no pose_frame: the PoseStamped is the camera's own
    assert "pose_frame" not in as_camera.metadata
    assert not np.allclose(as_camera[0].T_map_cam, frames[0].T_map_cam, atol=1e-3)
    with pytest.raises(SequenceError, match=r"pose_frame names the frame of a .*; pose_topic '/tf_static' is tf"):
        open_sequence(bag, pose_topic="/tf_static", pose_frame="base_link")


def test_a_pose_frame_tf_never_connects_to_the_camera_is_refused(synthetic, tmp_path):
    seq, frames = synthetic
    bag = mounted_bag(tmp_path / "apart.bag", seq, frames[:2], mount_frame="base_footprint")
    with pytest.raises(SequenceError, match=r"tf \(/tf_static\) never connects the pose's frame 'base_link' to "
                                            r"the camera's 'camera_optical': it has no frame 'base_link'"):
        open_sequence(bag)

    def unrelated(b):
        b.tf("/tf_static", frames[0].stamp, [("base_link", "arm", np.eye(4)), ("mast", "cam", np.eye(4))])

    apart = one_frame_bag(tmp_path / "apart2.bag", seq, frames[0], extra=unrelated)
    with pytest.raises(SequenceError, match=r"tf chain from 'base_link' to 'cam' never connects \('cam' reaches "
                                            r"cam -> mast; 'base_link' reaches base_link\)"):
        open_sequence(apart, pose_frame="base_link")
    nothing = one_frame_bag(tmp_path / "notf.bag", seq, frames[0])
    with pytest.raises(SequenceError, match=r"topic /pose gives frame 'base_link', not the camera's 'cam', and the "
                                            r"bag has no /tf_static or /tf"):
        open_sequence(nothing, pose_frame="base_link")


def test_options_name_the_topics_and_frames(tum, tmp_path):
    seq, frames = tum
    bag = write_tum_layout(tmp_path / "tum.bag", frames[:2], seq.K, seq.width, seq.height, lz4=True)
    read = RosbagSequence(bag, rgb_topic="/camera/rgb/image_color", depth_topic="/camera/depth/image",
                          info_topic="/camera/depth/camera_info", camera_frame="/openni_camera",
                          world_frame="world")
    opt = link_optical()
    for f, g in zip(read, frames[:2]):            # the link's pose: the optical frame less its offset
        assert np.allclose(f.T_map_cam, g.T_map_cam @ np.linalg.inv(opt), atol=1e-6)
    # the chain may also run down from a frame below the root: the camera in its own link frame
    own = RosbagSequence(bag, camera_frame="openni_rgb_optical_frame", world_frame="openni_camera")
    assert np.allclose(own[0].T_map_cam, opt, atol=1e-9)


def test_poses_are_interpolated_linearly_and_by_slerp():
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler("z", [[0.0], [90.0]], degrees=True).as_quat()
    track = PoseTrack([10.0, 12.0], [[0, 0, 0], [2, 4, 6]], q, "test")
    T, valid = track.at([9.0, 10.5, 12.0, 12.5])
    assert valid.tolist() == [False, True, True, False]
    assert np.allclose(T[1, :3, 3], [0.5, 1.0, 1.5])
    assert np.allclose(T[1, :3, :3], Rotation.from_euler("z", 22.5, degrees=True).as_matrix())
    assert np.allclose(T[2, :3, :3], Rotation.from_euler("z", 90, degrees=True).as_matrix())


@pytest.mark.parametrize("ros", ["odom.bag", "odom_ros2"])
def test_odometry_gives_the_poses(synthetic, tmp_path, ros):
    seq, frames = synthetic
    with Bag(tmp_path / ros) as bag:
        bag.camera_info("/camera_info", frames[0].stamp, "cam", seq.K, 64, 48)
        for f in frames:
            bag.odometry("/odom", f.stamp, "odom", "cam", f.T_map_cam)
            mono = f.seq == 0
            bag.image("/image", f.stamp, "cam", f.rgb[:, :, 0] if mono else f.rgb, "mono8" if mono else "rgb8")
            bag.image("/depth", f.stamp, "cam", depth_to_units(f.depth, 1000.0), "16UC1")
    read = open_sequence(tmp_path / ros)
    assert read.topics["pose"] == "/odom"
    same_frames(list(read)[1:], frames[1:])
    assert np.array_equal(read[0].rgb, np.repeat(frames[0].rgb[:, :, :1], 3, axis=2))   # mono8: gray to RGB


def test_frames_without_a_pose_in_span_or_a_depth_image_are_dropped(synthetic, tmp_path):
    seq, frames = synthetic
    path = tmp_path / "late.bag"
    with Bag(path) as bag:
        bag.camera_info("/info", 0.0, "cam", seq.K, 64, 48)
        for f in frames:
            bag.image("/rgb", f.stamp, "cam", f.rgb, "rgb8")
            if f.seq != 2:
                bag.image("/depth", f.stamp, "cam", depth_to_units(f.depth, 1000.0), "16UC1")
            if f.seq >= 1:
                bag.pose_stamped("/pose", f.stamp, "map", f.T_map_cam)
    read = open_sequence(path)
    assert len(read) == 4 and read.dropped == 2
    assert np.allclose(read.stamps, [f.stamp for f in frames if f.seq not in (0, 2)])


def test_fusemap_sequence_info_prints_a_bag(tum, tmp_path, capsys):
    seq, frames = tum
    bag = write_tum_layout(tmp_path / "tum.bag", frames[:2], seq.K, seq.width, seq.height)
    assert sequence_cli(["info", str(bag), "--check"]) == 0
    out = capsys.readouterr().out
    assert "layout            rosbag" in out and "checked_frames    2" in out
    assert sequence_cli(["info", str(bag), "--json", "--info-topic", "/camera/depth/camera_info",
                         "--world-frame", "/world"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["layout"], info["frames"], info["metadata"]["topics"]["info"]) == \
        ("rosbag", 2, "/camera/depth/camera_info")
    assert sequence_cli(["info", str(bag), "--rgb-topic", "/camera/depth/image",
                         "--depth-topic", "/camera/rgb/image_color"]) == 2
    assert "topic /camera/depth/image: message 0 has image encoding '32FC1'; one of rgb8" in capsys.readouterr().err


def test_a_bag_under_the_data_root_opens_and_one_outside_is_refused(tum, tmp_path):
    seq, frames = tum
    root, elsewhere = tmp_path / "data", tmp_path / "elsewhere"
    root.mkdir()
    elsewhere.mkdir()
    write_tum_layout(root / "tum.bag", frames[:1], seq.K, seq.width, seq.height)
    assert len(open_sequence(root / "tum.bag", within=root)) == 1
    write_tum_layout(elsewhere / "out.bag", frames[:1], seq.K, seq.width, seq.height)
    (root / "link.bag").symlink_to(elsewhere / "out.bag")
    with pytest.raises(OutsideRoot):
        open_sequence(root / "link.bag", within=root)
    # a ROS 2 bag whose storage file is a link out of the data root
    write_posed(elsewhere / "r2", frames[:1], seq.K, seq.width, seq.height)
    (root / "r2").mkdir()
    shutil.copy(elsewhere / "r2" / "metadata.yaml", root / "r2" / "metadata.yaml")
    (root / "r2" / "r2.db3").symlink_to(elsewhere / "r2" / "r2.db3")
    with pytest.raises(OutsideRoot, match="r2.db3"):
        open_sequence(root / "r2", within=root)


def test_a_job_takes_a_bag_as_a_sequence_source():
    from fusemap.jobs.model import SourceKind
    from fusemap.jobs.options import check_request

    for source in ("runs/tum.bag", "runs/r2", "tum.bag"):
        assert check_request(source, "3d", {}) is SourceKind.SEQUENCE


# -- the map --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pipeline():
    from fusemap.models.registry import load_2d, load_3d
    from fusemap.pipeline import Pipeline

    d2, d3 = load_2d(), load_3d()
    return lambda seq: Pipeline(modes=("fused+propsel",), detector2d=d2, detector3d=d3).run(seq)["fused+propsel"]


def same_map(a, b):
    sa, sb = a.map.snapshot(), b.map.snapshot()
    assert a.frames == b.frames
    assert sa.ids.tolist() == sb.ids.tolist() and len(sa.ids) > 0
    assert np.allclose(sa.centroids, sb.centroids, atol=1e-6) and np.allclose(sa.probs, sb.probs, atol=1e-6)


def test_the_map_from_a_bag_is_the_map_from_its_folder(synthetic, tum, tmp_path, pipeline):
    seq, frames = synthetic
    bag = write_posed(tmp_path / "sim", frames, seq.K, 64, 48, storage="mcap")
    same_map(pipeline(open_sequence(bag)), pipeline(seq))
    tseq, tframes = tum
    tbag = write_tum_layout(tmp_path / "tum.bag", tframes, tseq.K, tseq.width, tseq.height)
    same_map(pipeline(open_sequence(tbag)), pipeline(tseq))


# -- refusals -------------------------------------------------------------------------------------


def one_frame_bag(path: Path, seq, f, rgb_encoding="rgb8", depth=None, info=True, pose=True, extra=None):
    with Bag(path) as bag:
        if info:
            bag.camera_info("/cam/camera_info", f.stamp, "cam", seq.K, 64, 48)
        if pose:
            bag.pose_stamped("/pose", f.stamp, "map", f.T_map_cam)
        bag.image("/cam/image", f.stamp, "cam", f.rgb if rgb_encoding != "yuv422" else f.rgb[:, :, :2],
                  rgb_encoding)
        bag.image("/depth", f.stamp, "cam", depth_to_units(f.depth, 1000.0) if depth is None else depth, "16UC1")
        if extra:
            extra(bag)
    return path


def test_an_unknown_image_encoding_is_named(synthetic, tmp_path):
    seq, frames = synthetic
    bag = one_frame_bag(tmp_path / "yuv.bag", seq, frames[0], rgb_encoding="yuv422")
    with pytest.raises(SequenceError, match=r"no colour image topic.*/cam/image \(yuv422\)"):
        open_sequence(bag)
    with pytest.raises(SequenceError, match=r"topic /cam/image: message 0 has image encoding 'yuv422'"):
        open_sequence(bag, rgb_topic="/cam/image")


def test_a_depth_image_of_another_size_is_refused(synthetic, tmp_path):
    seq, frames = synthetic
    bag = one_frame_bag(tmp_path / "small.bag", seq, frames[0], depth=np.zeros((24, 32), np.uint16))
    with pytest.raises(SequenceError, match=r"topic /depth: message 0 is 32x24, the colour image .* is 64x48"):
        open_sequence(bag)


def test_no_camera_info_is_refused(synthetic, tmp_path):
    seq, frames = synthetic
    with pytest.raises(SequenceError, match=r"no sensor_msgs/msg/CameraInfo topic"):
        open_sequence(one_frame_bag(tmp_path / "noinfo.bag", seq, frames[0], info=False))


def test_no_pose_source_is_refused(synthetic, tmp_path):
    seq, frames = synthetic
    with pytest.raises(SequenceError, match=r"no pose source"):
        open_sequence(one_frame_bag(tmp_path / "nopose.bag", seq, frames[0], pose=False))


@pytest.mark.parametrize("ros", [1, 2])
def test_a_bag_without_poses_opens_at_the_identity_when_poses_are_not_required(tum, tmp_path, ros):
    """The TUM sample as a bag with no pose topic and no tf: refused naming options.poses;
    with poses_required=False (options.poses "odometry") every frame at the identity."""
    seq, frames = tum
    bag = write_posed(tmp_path / ("noposes.bag" if ros == 1 else "noposes"), frames, seq.K, seq.width, seq.height,
                      skip=("pose",))
    with pytest.raises(SequenceError, match=r'no pose source.*options.poses: "odometry" estimates them'):
        open_sequence(bag)
    read = open_sequence(bag, poses_required=False)
    assert (len(read), read.dropped, read.metadata["poses"]) == (5, 0, "none")
    assert "pose" not in read.topics and "pose" not in read.metadata["topics"]
    got = list(read)
    assert all(np.array_equal(f.T_map_cam, np.eye(4)) for f in got)
    same_frames(got, [dataclasses.replace(f, T_map_cam=np.eye(4)) for f in frames], depth_atol=0.0005)
    # a bag with poses keeps them whatever poses_required says
    posed = write_posed(tmp_path / "posed", frames[:2], seq.K, seq.width, seq.height)
    with_poses = open_sequence(posed, poses_required=False)
    assert "poses" not in with_poses.metadata
    assert np.allclose(with_poses[1].T_map_cam, frames[1].T_map_cam, atol=1e-6)


def test_a_tf_chain_that_never_connects_is_refused(synthetic, tmp_path):
    seq, frames = synthetic
    f = frames[0]

    def tf(bag):
        bag.tf("/tf", f.stamp, [("odom", "base_link", np.eye(4)), ("map", "elsewhere", np.eye(4))])
        bag.tf("/tf_static", f.stamp, [("base_link", "cam", link_optical())])

    bag = one_frame_bag(tmp_path / "tf.bag", seq, f, pose=False, extra=tf)
    with pytest.raises(SequenceError, match=r"tf chain from 'map' to 'cam' never connects.*cam -> base_link -> odom"):
        open_sequence(bag, world_frame="map")
    with pytest.raises(SequenceError, match=r"tf has no frame 'camera_link' \(camera_frame\)"):
        open_sequence(bag, camera_frame="camera_link")
    read = open_sequence(bag)                         # /tf alone: the camera's root, odom
    assert read.metadata["world_frame"] == "odom" and np.allclose(read[0].T_map_cam, link_optical())


def test_several_candidate_topics_need_an_option(synthetic, tmp_path):
    seq, frames = synthetic
    f = frames[0]
    bag = one_frame_bag(tmp_path / "two.bag", seq, f,
                        extra=lambda b: b.pose_stamped("/other_pose", f.stamp, "map", f.T_map_cam))
    with pytest.raises(SequenceError, match=r"several pose topics \(/other_pose, /pose\): name one with pose_topic"):
        open_sequence(bag)
    assert len(open_sequence(bag, pose_topic="/pose")) == 1
    two = one_frame_bag(tmp_path / "two_rgb.bag", seq, f,
                        extra=lambda b: b.image("/cam2/image", f.stamp, "cam", f.rgb, "rgb8"))
    with pytest.raises(SequenceError, match=r"several colour image topics \(/cam/image, /cam2/image\): "
                                            r"name one with rgb_topic"):
        open_sequence(two)
    with pytest.raises(SequenceError, match=r"rgb_topic '/nope': no such topic"):
        open_sequence(two, rgb_topic="/nope")


def test_a_truncated_or_corrupt_bag_is_one_sequence_error(synthetic, tmp_path):
    seq, frames = synthetic
    bag = write_posed(tmp_path / "whole.bag", frames, seq.K, 64, 48)
    data = bag.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(SequenceError, match=r"cut.bag: cannot read the bag"):
        open_sequence(cut)
    r2 = write_posed(tmp_path / "r2", frames, seq.K, 64, 48)
    db = r2 / "r2.db3"
    raw = bytearray(db.read_bytes())
    raw[100:4000] = b"\xff" * 3900
    db.write_bytes(bytes(raw))
    with pytest.raises(SequenceError, match=r"cannot read the bag"):
        open_sequence(r2)
    mcap = write_posed(tmp_path / "m", frames, seq.K, 64, 48, storage="mcap")
    f = mcap / "m.mcap"
    f.write_bytes(f.read_bytes()[:-200])
    with pytest.raises(SequenceError, match=r"cannot read the bag"):
        open_sequence(mcap)

"""ROS bags as sequences: bags written with rosbags' own writers (ROS 1, ROS 2 SQLite 3 and MCAP)
from the committed TUM sample and from a synthetic scene read back frame for frame, and map for
map as the folders they were written from; one test per refusal."""

from __future__ import annotations

import dataclasses
import json
import shutil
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
        self.connections = {}
        if lz4:                                   # ROS 1's compressed chunks
            self.writer.set_compression(Writer1.CompressionFormat.LZ4)

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()

    def t(self, name):
        return self.ts.types[name]

    def header(self, stamp: float, frame_id: str):
        sec = int(np.floor(stamp))
        time = self.t("builtin_interfaces/msg/Time")(sec=sec, nanosec=int(round((stamp - sec) * 1e9)))
        kw = {"seq": 0} if self.ros1 else {}
        return self.t("std_msgs/msg/Header")(stamp=time, frame_id=frame_id, **kw)

    def write(self, topic: str, msgtype: str, msg, stamp: float) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)
        data = self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)
        self.writer.write(self.connections[topic], int(round(stamp * 1e9)), data)

    def image(self, topic: str, stamp: float, frame_id: str, pixels: np.ndarray, encoding: str) -> None:
        pixels = np.ascontiguousarray(pixels)
        h, w = pixels.shape[:2]
        msg = self.t("sensor_msgs/msg/Image")(
            header=self.header(stamp, frame_id), height=h, width=w, encoding=encoding, is_bigendian=0,
            step=pixels.nbytes // h, data=pixels.view(np.uint8).reshape(-1))
        self.write(topic, "sensor_msgs/msg/Image", msg, stamp)

    def compressed(self, topic: str, stamp: float, frame_id: str, data: bytes, fmt: str) -> None:
        msg = self.t("sensor_msgs/msg/CompressedImage")(header=self.header(stamp, frame_id), format=fmt,
                                                        data=np.frombuffer(data, np.uint8))
        self.write(topic, "sensor_msgs/msg/CompressedImage", msg, stamp)

    def camera_info(self, topic: str, stamp: float, frame_id: str, K, width: int, height: int) -> None:
        ROI = self.t("sensor_msgs/msg/RegionOfInterest")
        k, d, r, p = ("K", "D", "R", "P") if self.ros1 else ("k", "d", "r", "p")
        fields = {k: np.asarray(K, np.float64).reshape(-1), d: np.zeros(5), r: np.eye(3).reshape(-1),
                  p: np.hstack([np.asarray(K, np.float64), np.zeros((3, 1))]).reshape(-1)}
        msg = self.t("sensor_msgs/msg/CameraInfo")(
            header=self.header(stamp, frame_id), height=height, width=width, distortion_model="plumb_bob",
            binning_x=0, binning_y=0, roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            **fields)
        self.write(topic, "sensor_msgs/msg/CameraInfo", msg, stamp)

    def _pose(self, T):
        from scipy.spatial.transform import Rotation  # lazy: scipy, the quaternion of a test pose

        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        return (self.t("geometry_msgs/msg/Point")(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                self.t("geometry_msgs/msg/Quaternion")(x=x, y=y, z=z, w=w))

    def pose_stamped(self, topic: str, stamp: float, frame_id: str, T) -> None:
        position, orientation = self._pose(T)
        msg = self.t("geometry_msgs/msg/PoseStamped")(
            header=self.header(stamp, frame_id),
            pose=self.t("geometry_msgs/msg/Pose")(position=position, orientation=orientation))
        self.write(topic, "geometry_msgs/msg/PoseStamped", msg, stamp)

    def odometry(self, topic: str, stamp: float, frame_id: str, child: str, T) -> None:
        position, orientation = self._pose(T)
        pose = self.t("geometry_msgs/msg/PoseWithCovariance")(
            pose=self.t("geometry_msgs/msg/Pose")(position=position, orientation=orientation), covariance=np.zeros(36))
        zero = self.t("geometry_msgs/msg/Vector3")(x=0.0, y=0.0, z=0.0)
        twist = self.t("geometry_msgs/msg/TwistWithCovariance")(
            twist=self.t("geometry_msgs/msg/Twist")(linear=zero, angular=zero), covariance=np.zeros(36))
        msg = self.t("nav_msgs/msg/Odometry")(header=self.header(stamp, frame_id), child_frame_id=child,
                                             pose=pose, twist=twist)
        self.write(topic, "nav_msgs/msg/Odometry", msg, stamp)

    def tf(self, topic: str, stamp: float, edges) -> None:
        """``edges``: (parent, child, T_parent_child) triples, one TFMessage."""
        out = []
        for parent, child, T in edges:
            p, q = self._pose(T)
            out.append(self.t("geometry_msgs/msg/TransformStamped")(
                header=self.header(stamp, parent), child_frame_id=child,
                transform=self.t("geometry_msgs/msg/Transform")(
                    translation=self.t("geometry_msgs/msg/Vector3")(x=p.x, y=p.y, z=p.z), rotation=q)))
        msgtype = TF1 if self.ros1 else "tf2_msgs/msg/TFMessage"
        self.write(topic, msgtype, self.t(msgtype)(transforms=out), stamp)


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


def write_posed(path: Path, frames, K, width, height, storage="sqlite3", encoding="rgb8", skip=()) -> Path:
    """A robot-style bag: colour, 16UC1 depth (mm), CameraInfo, PoseStamped on /camera/pose;
    ``skip`` leaves kinds out ("info", "pose")."""
    with Bag(path, storage) as bag:
        for f in frames:
            if "info" not in skip:
                bag.camera_info("/camera/color/camera_info", f.stamp, "camera_color_optical_frame", K, width, height)
            if "pose" not in skip:
                bag.pose_stamped("/camera/pose", f.stamp - 0.001, "map", f.T_map_cam)
                bag.pose_stamped("/camera/pose", f.stamp + 0.001, "map", f.T_map_cam)
            rgb = f.rgb[:, :, ::-1] if encoding == "bgr8" else f.rgb
            bag.image("/camera/color/image_raw", f.stamp, "camera_color_optical_frame", rgb, encoding)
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

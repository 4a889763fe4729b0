"""rmw_zenoh's key format and attachment (fusemap/runtime/ros2.py) against rmw_zenoh's own
documented examples, and the frame assembler without a bus: colour and depth paired by stamp,
the pose interpolated (PoseStamped, tf chains with static edges; an Odometry or PoseStamped
of the robot's base composed with tf to the camera), bad input refused naming the topic and the
reason."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("rosbags")

from fusemap.runtime.ros2 import (CHAIN_WAIT, KEEP, FrameAssembler, Refused, attachment, dds_type_name,  # noqa: E402
                                  parse_attachment, topic_key, typestore)
from tests.ros_messages import Messages, compressed_colour, compressed_depth  # noqa: E402

TS = typestore()
M = Messages(TS)
K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])


def test_the_topic_key_is_rmw_zenohs_documented_example():
    # rmw_zenoh docs/design.md: "chatter" with ROS_DOMAIN_ID=0, and under the /robot1 namespace
    chatter = "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    assert topic_key(0, "/chatter", "std_msgs/msg/String", TS.hash_rihs01("std_msgs/msg/String")) == chatter
    assert topic_key(0, "/robot1/chatter", "std_msgs/msg/String", "H") == "0/robot1/chatter/std_msgs::msg::dds_::String_/H"
    assert topic_key(2, "/camera/color/image_raw", "sensor_msgs/msg/Image") == \
        "2/camera/color/image_raw/sensor_msgs::msg::dds_::Image_/*"
    assert topic_key(0, "/camera/color/image_raw", "sensor_msgs/msg/Image", key_format="ros2dds") == "camera/color/image_raw"
    assert dds_type_name("tf2_msgs/msg/TFMessage") == "tf2_msgs::msg::dds_::TFMessage_"
    for bad in ("chatter", "/", "/a//b", "/a/*"):
        with pytest.raises(ValueError):
            topic_key(0, bad, "std_msgs/msg/String")
    with pytest.raises(ValueError):
        topic_key(233, "/chatter", "std_msgs/msg/String")


def test_the_attachment_is_sequence_timestamp_and_gid_little_endian():
    gid = bytes(range(16))
    a = attachment(7, 1_718_000_000_123_456_789, gid)
    assert len(a) == 33 and a[:8] == (7).to_bytes(8, "little") and a[16] == 16 and a[17:] == gid
    assert parse_attachment(a) == (7, 1_718_000_000_123_456_789, gid)
    with pytest.raises(ValueError):
        parse_attachment(a[:20])


def image(stamp, pixels, encoding):
    return M.image(stamp, "cam", pixels, encoding)


def info(k=K, w=8, h=6):
    return M.camera_info(0.0, "cam", k, w, h)


def moved(x):
    T = np.eye(4)
    T[0, 3] = x
    return T


def pose(stamp, x):
    return M.pose_stamped(stamp, "map", moved(x))


def tf(stamp, parent, child, x):
    return M.tf(stamp, [(parent, child, moved(x))])


def roundtrip(msg, msgtype):
    return TS.deserialize_cdr(TS.serialize_cdr(msg, msgtype), msgtype)


RGB = np.arange(6 * 8 * 3, dtype=np.uint8).reshape(6, 8, 3)
MM = np.full((6, 8), 1500, np.uint16)


def assembler(**kw):
    return FrameAssembler("/rgb", "/depth", "/info", kw.pop("pose_topic", "/pose"), **kw)


def test_colour_and_depth_pair_by_stamp_and_the_pose_is_interpolated_at_the_colour_stamp():
    a = assembler(pose_type="pose_stamped")
    assert a.camera_info(roundtrip(info(), "sensor_msgs/msg/CameraInfo")) == []
    assert a.pose(pose(10.0, 0.0)) == []
    assert a.colour(image(10.5, RGB[:, :, ::-1], "bgr8")) == []
    assert a.depth(image(10.49, MM, "16UC1")) == []                  # paired, waiting for a pose after 10.5
    (frame,) = a.pose(pose(11.0, 1.0))
    assert frame.stamp == pytest.approx(10.5) and np.array_equal(frame.rgb, RGB)
    assert np.allclose(frame.depth, 1.5) and np.allclose(frame.K, K)
    assert frame.T_map_cam[0, 3] == pytest.approx(0.5)
    # a colour image whose depth never comes within 0.02 s is dropped once a later depth shows it
    assert a.colour(image(10.6, RGB, "rgb8")) == [] and a.depth(image(10.7, MM, "16UC1")) == []
    assert a.dropped == 1 and not a.colours


def test_tf_chains_with_static_edges_give_the_pose():
    a = assembler(pose_type="tf", pose_topic="/tf", world_frame="map")
    a.camera_info(info())
    a.pose(tf(0.0, "base", "cam", 0.25), "/tf_static")
    a.pose(tf(1.0, "map", "base", 0.0), "/tf")
    a.colour(image(1.5, RGB, "rgb8"))
    assert a.depth(image(1.5, MM, "16UC1")) == []
    (frame,) = a.pose(tf(2.0, "map", "base", 1.0), "/tf")
    assert frame.T_map_cam[0, 3] == pytest.approx(0.75)


def test_compressed_depth_is_read_as_the_bags_read_it():
    a = assembler(pose_type="pose_stamped")
    a.camera_info(info())
    a.pose(pose(1.0, 0.0))
    data, fmt = compressed_depth(MM, "16UC1")
    msg = roundtrip(M.compressed(1.5, "cam", data, fmt), "sensor_msgs/msg/CompressedImage")
    a.colour(image(1.5, RGB, "rgb8"))
    assert a.depth(msg) == []
    (frame,) = a.pose(pose(2.0, 1.0))
    assert np.array_equal(frame.depth, np.full((6, 8), 1.5, np.float32))
    with pytest.raises(Refused) as e:              # the bag reader's errors, as a refusal of the topic
        a.depth(M.compressed(2.5, "cam", data[:8], fmt))
    assert (e.value.topic, e.value.reason) == ("/depth", "bad_image") and "too few" in e.value.problem


@pytest.mark.parametrize("codec", ["png", "jpeg"])
def test_compressed_colour_is_decoded_as_the_bags_decode_it(codec):
    a = assembler(pose_type="pose_stamped")
    a.camera_info(info())
    a.pose(pose(1.0, 0.0))
    data, fmt = compressed_colour(RGB, codec)
    assert fmt == f"rgb8; {codec} compressed bgr8"
    a.colour(roundtrip(M.compressed(1.5, "cam", data, fmt), "sensor_msgs/msg/CompressedImage"))
    assert a.depth(image(1.5, MM, "16UC1")) == []
    (frame,) = a.pose(pose(2.0, 1.0))
    assert frame.rgb.shape == RGB.shape and frame.rgb.dtype == np.uint8
    if codec == "png":
        assert np.array_equal(frame.rgb, RGB)
    else:
        assert np.abs(frame.rgb.astype(int) - RGB).mean() < 16      # jpeg's loss on an 8x6 gradient
    with pytest.raises(Refused) as e:
        a.colour(M.compressed(2.5, "cam", data[:20], fmt))
    assert (e.value.topic, e.value.reason) == ("/rgb", "bad_image")


COMPRESSED_16UC1 = compressed_depth(MM, "16UC1")[0]


@pytest.mark.parametrize("feed,topic,reason", [
    (lambda a: a.colour(M.compressed(1.0, "cam", b"x" * 40, "rgb8; tiff compressed bgr8")), "/rgb", "encoding"),
    (lambda a: a.colour(M.compressed(1.0, "cam", b"x" * 40, "rgb8; png compressed bgr8")), "/rgb", "bad_image"),
    (lambda a: a.depth(M.compressed(1.0, "cam", COMPRESSED_16UC1, "16UC1; compressedDepth zstd")), "/depth", "encoding"),
    (lambda a: a.depth(M.compressed(1.0, "cam", COMPRESSED_16UC1, "8UC1; compressedDepth")), "/depth", "encoding"),
    (lambda a: a.depth(M.compressed(1.0, "cam", COMPRESSED_16UC1, "rgb8; jpeg compressed bgr8")), "/depth", "encoding"),
    (lambda a: a.depth(M.compressed(1.0, "cam", COMPRESSED_16UC1[:20], "16UC1; compressedDepth")), "/depth",
     "bad_image"),
    (lambda a: a.depth(dataclasses.replace(image(1.0, MM, "16UC1"), data=MM.view(np.uint8).reshape(-1)[:10])),
     "/depth", "bad_image"),
])
def test_an_image_of_a_format_not_read_is_refused_as_encoding_and_a_bad_one_as_bad_image(feed, topic, reason):
    """A CompressedImage's format names what it holds, as an Image's encoding does: one the bridge
    does not read (a codec, a compressedDepth encoding or codec, colour on the depth topic) is
    ``encoding``; one it reads whose bytes are wrong is ``bad_image``."""
    a = assembler(pose_type="pose_stamped")
    with pytest.raises(Refused) as e:
        feed(a)
    assert (e.value.topic, e.value.reason) == (topic, reason), e.value.problem


@pytest.mark.parametrize("feed,topic,reason", [
    (lambda a: a.colour(image(1.0, RGB[:, :, :2].copy(), "yuv422")), "/rgb", "encoding"),
    (lambda a: a.depth(image(1.0, MM.astype(np.float64), "64FC1")), "/depth", "encoding"),
    (lambda a: (a.colour(image(1.0, RGB, "rgb8")), a.depth(image(1.0, MM[:3].copy(), "16UC1"))), "/depth", "depth_size"),
    (lambda a: a.camera_info(info(k=np.zeros((3, 3)))), "/info", "bad_camera_info"),
])
def test_bad_input_is_refused_naming_the_topic_and_the_reason(feed, topic, reason):
    a = assembler(pose_type="pose_stamped")
    with pytest.raises(Refused) as e:
        feed(a)
    assert (e.value.topic, e.value.reason) == (topic, reason)


def test_a_frame_before_the_first_camera_info_waits_for_it():
    """A driver publishes CameraInfo beside each image, and it may come after the image: the pair
    waits, and comes out with the CameraInfo's K once it and a pose after its stamp are there."""
    a = assembler(pose_type="pose_stamped")
    a.pose(pose(0.5, 0.0))
    a.colour(image(1.0, RGB, "rgb8"))
    assert a.depth(image(1.0, MM, "16UC1")) == [] and len(a.pending) == 1
    assert a.pose(pose(2.0, 0.0)) == []                              # the pose is there, K is not
    made = a.camera_info(info())
    assert [f.stamp for f in made] == [1.0] and np.array_equal(made[0].K, K) and not a.pending


def test_frames_past_the_wait_with_no_camera_info_are_refused_oldest_first():
    a = assembler(pose_type="pose_stamped")
    for i in range(KEEP):
        a.colour(image(1.0 + i, RGB, "rgb8"))
        assert a.depth(image(1.0 + i, MM, "16UC1")) == []
    a.colour(image(1.0 + KEEP, RGB, "rgb8"))
    with pytest.raises(Refused) as e:
        a.depth(image(1.0 + KEEP, MM, "16UC1"))
    assert (e.value.topic, e.value.reason) == ("/info", "no_camera_info") and "at 1.000000" in str(e.value)
    assert len(a.pending) == KEEP and a.pending[0][0].stamp == 2.0


def test_a_frame_with_no_pose_or_another_size_than_its_camera_info_is_refused():
    a = assembler(pose_type="pose_stamped")
    a.camera_info(info())
    a.pose(pose(2.0, 0.0))
    a.colour(image(1.5, RGB, "rgb8"))
    with pytest.raises(Refused) as e:
        a.depth(image(1.5, MM, "16UC1"))
    assert e.value.reason == "no_pose"
    a.camera_info(info(w=16, h=12))                                 # the images are 8x6
    a.colour(image(1.9, RGB, "rgb8"))
    with pytest.raises(Refused) as e:
        a.depth(image(1.9, MM, "16UC1"))
    assert e.value.reason == "image_size"


def posed(rotvec, t):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


# a camera on a robot: base_link -> camera_link -> the optical frame (z forward, x right, y down)
T_BASE_LINK = posed([0.0, 0.1, 0.2], [0.2, 0.0, 0.5])
T_LINK_CAM = posed([-np.pi / 2, 0.0, -np.pi / 2], [0.01, -0.03, 0.0])
MOUNT = [("base_link", "camera_link", T_BASE_LINK), ("camera_link", "cam", T_LINK_CAM)]
T_MAP_CAM = [posed([0.1, -0.2, 0.3], [1.0, 2.0, 0.3]), posed([0.2, -0.1, 0.5], [1.5, 2.2, 0.3]),
             posed([0.3, 0.1, 0.6], [1.7, 2.3, 0.4])]


def camera_frames(a, pose_msg, static_first: bool = True):
    """Two frames at 1 and 2 through ``a``, the camera in the map at 1, 2 and 3 as T_MAP_CAM
    says, each pose given by ``pose_msg(stamp, T_map_cam)``; /tf_static's MOUNT before the
    images (``static_first``) or after them. (At the poses' stamps: between them, the base's
    pose interpolated and composed is not the camera's interpolated, as rotations turn.)"""
    a.camera_info(info())
    if static_first:
        a.pose(M.tf(0.0, MOUNT), "/tf_static")
    out = []
    for stamp, T in zip((1.0, 2.0, 3.0), T_MAP_CAM):
        out += a.pose(pose_msg(stamp, T))
        if stamp < 3.0:
            out += a.colour(image(stamp, RGB, "rgb8")) + a.depth(image(stamp, MM, "16UC1"))
    if not static_first:
        assert out == [] and len(a.pending) == 2                    # waiting for the chain
        out += a.pose(M.tf(0.0, MOUNT), "/tf_static")
    return out


def test_an_odometry_of_the_base_is_composed_with_tf_static_to_the_camera():
    """/odom gives base_link in odom; /tf_static takes base_link to the optical frame: the frames'
    T_map_cam are those an Odometry of the camera itself gives (the bag reader's composition)."""
    T_BASE_CAM = T_BASE_LINK @ T_LINK_CAM
    own = camera_frames(assembler(pose_type="odometry"), lambda s, T: M.odometry(s, "map", "cam", T))
    for static_first in (True, False):
        a = assembler(pose_type="odometry")
        frames = camera_frames(a, lambda s, T: roundtrip(M.odometry(s, "map", "base_link", T @ np.linalg.inv(T_BASE_CAM)),
                                                         "nav_msgs/msg/Odometry"), static_first)
        assert [f.stamp for f in frames] == pytest.approx([1.0, 2.0]) and len(own) == 2
        for f, g in zip(frames, own):
            assert np.abs(f.T_map_cam - g.T_map_cam).max() < 1e-9
        assert np.abs(frames[1].T_map_cam - T_MAP_CAM[1]).max() < 1e-9
    # an Odometry of another child frame than the first is refused: name the frame
    with pytest.raises(Refused) as e:
        a.pose(M.odometry(4.0, "map", "base_footprint", np.eye(4)))
    assert e.value.reason == "bad_pose" and "'base_footprint'" in e.value.problem


def test_a_pose_stamped_of_the_pose_frame_is_composed_with_tf_to_the_camera():
    T_BASE_CAM = T_BASE_LINK @ T_LINK_CAM
    own = camera_frames(assembler(pose_type="pose_stamped"), lambda s, T: M.pose_stamped(s, "map", T))
    a = assembler(pose_type="pose_stamped", pose_frame="base_link")
    frames = camera_frames(a, lambda s, T: M.pose_stamped(s, "map", T @ np.linalg.inv(T_BASE_CAM)))
    assert len(frames) == len(own) == 2
    for f, g in zip(frames, own):
        assert np.abs(f.T_map_cam - g.T_map_cam).max() < 1e-9
    # a dynamic edge on /tf: frames wait until it covers their stamp
    a = assembler(pose_type="pose_stamped", pose_frame="base_link")
    a.camera_info(info())
    a.pose(M.tf(0.0, MOUNT[:1]), "/tf_static")
    a.pose(M.tf(1.0, MOUNT[1:]), "/tf")
    a.pose(pose(1.0, 0.0))
    a.pose(pose(3.0, 2.0))
    assert a.colour(image(1.5, RGB, "rgb8")) + a.depth(image(1.5, MM, "16UC1")) == []
    (frame,) = a.pose(M.tf(2.0, MOUNT[1:]), "/tf")
    assert np.abs(frame.T_map_cam - moved(0.5) @ T_BASE_LINK @ T_LINK_CAM).max() < 1e-9


def test_a_pose_frame_tf_never_connects_to_the_camera_is_refused_naming_both():
    a = assembler(pose_type="odometry")
    a.camera_info(info())
    a.pose(M.tf(0.0, [("base_link", "camera_link", T_BASE_LINK), ("other_link", "cam", T_LINK_CAM)]), "/tf_static")
    a.pose(M.odometry(0.0, "map", "base_link", np.eye(4)))
    a.pose(M.odometry(100.0, "map", "base_link", np.eye(4)))
    for k in range(CHAIN_WAIT):                                      # these wait for the chain
        assert a.colour(image(1.0 + k, RGB, "rgb8")) + a.depth(image(1.0 + k, MM, "16UC1")) == []
    a.colour(image(1.0 + CHAIN_WAIT, RGB, "rgb8"))
    with pytest.raises(Refused) as e:
        a.depth(image(1.0 + CHAIN_WAIT, MM, "16UC1"))
    assert (e.value.topic, e.value.reason) == ("tf", "no_tf_chain")          # /tf and /tf_static, not one
    assert "'base_link'" in e.value.problem and "'cam'" in e.value.problem and "at 1.000000" in e.value.problem
    assert len(a.pending) == CHAIN_WAIT                              # the oldest went, the rest wait


def test_a_pose_no_track_takes_is_refused_when_it_comes_and_kept_out():
    a = assembler(pose_type="pose_stamped")
    a.camera_info(info())
    a.pose(pose(1.0, 0.0))
    bad = pose(2.0, 1.0)
    bad.pose.orientation.w = 0.0
    with pytest.raises(Refused) as e:
        a.pose(bad)
    assert (e.value.topic, e.value.reason) == ("/pose", "bad_pose") and "zero or non-finite" in e.value.problem
    edges = M.tf(0.0, [("base_link", "camera_link", np.eye(4)), ("camera_link", "cam", np.eye(4))])
    edges.transforms[1].transform.translation.x = np.nan
    with pytest.raises(Refused) as e:                                # the whole message, not its first edge
        a.pose(edges, "/tf_static")
    assert (e.value.topic, e.value.reason) == ("/tf_static", "bad_pose") and not a.tf_static
    a.colour(image(1.5, RGB, "rgb8"))
    a.depth(image(1.5, MM, "16UC1"))
    (frame,) = a.pose(pose(2.0, 1.0))
    assert frame.T_map_cam[0, 3] == pytest.approx(0.5)


def bridged(a, feed):
    """``feed()``'s frames and refusals as the bridge takes them (services/ros2bridge ``_handle``
    and ``_rest``: after a refusal, ``_resolve`` again until it refuses no more)."""
    refused = []
    try:
        return feed(), refused
    except Refused as e:
        refused.append((e.topic, e.reason))
    while True:
        try:
            return a._resolve(), refused
        except Refused as e:
            refused.append((e.topic, e.reason))


def test_a_refusal_keeps_the_frames_made_before_it():
    a = assembler(pose_type="pose_stamped")
    a.camera_info(info())                                            # 8x6
    a.pose(pose(1.0, 0.0))
    a.colour(image(1.5, RGB, "rgb8"))
    a.depth(image(1.5, MM, "16UC1"))
    big = np.zeros((12, 16, 3), np.uint8)
    a.colour(image(1.6, big, "rgb8"))
    a.depth(image(1.6, np.full((12, 16), 1500, np.uint16), "16UC1"))
    assert len(a.pending) == 2
    frames, refused = bridged(a, lambda: a.pose(pose(2.0, 1.0)))
    assert refused == [("/rgb", "image_size")]                       # once
    assert [f.stamp for f in frames] == pytest.approx([1.5]) and not a.pending
    frames, refused = bridged(a, lambda: a.pose(pose(3.0, 2.0)))        # nothing refused again, nothing left
    assert frames == [] and refused == []


def test_frames_waiting_for_a_pose_past_keep_are_refused_not_dropped_silently():
    a = assembler(pose_type="pose_stamped")                          # a pose topic that stopped
    a.camera_info(info())
    a.pose(pose(0.0, 0.0))
    for k in range(KEEP):                                            # these wait for a pose after them
        assert a.colour(image(1.0 + k, RGB, "rgb8")) + a.depth(image(1.0 + k, MM, "16UC1")) == []
    a.colour(image(1.0 + KEEP, RGB, "rgb8"))
    with pytest.raises(Refused) as e:
        a.depth(image(1.0 + KEEP, MM, "16UC1"))
    assert (e.value.topic, e.value.reason) == ("/pose", "no_pose") and "at 1.000000" in e.value.problem
    assert len(a.pending) == KEEP and a.pending[0][0].stamp == 2.0 and a.pending[-1][0].stamp == 1.0 + KEEP
    frames = a.pose(pose(100.0, 1.0))                                # the pose comes back: those kept go out
    assert [f.stamp for f in frames] == pytest.approx([2.0 + k for k in range(KEEP)])


def test_the_tf_pose_waits_only_for_its_own_chains_edges():
    # a /tf edge off the camera's chain (a gripper that stopped publishing) holds no frame back:
    # only map -> base -> cam is waited for
    a = assembler(pose_type="tf", pose_topic="/tf", world_frame="map")
    a.camera_info(info())
    a.pose(tf(0.0, "base", "cam", 0.25), "/tf_static")
    a.pose(tf(0.0, "map", "gripper", 0.0), "/tf")          # never again
    a.pose(tf(1.0, "map", "base", 0.0), "/tf")
    a.colour(image(1.5, RGB, "rgb8"))
    assert a.depth(image(1.5, MM, "16UC1")) == []          # its chain's /tf edge is not yet at 1.5
    (frame,) = a.pose(tf(2.0, "map", "base", 1.0), "/tf")
    assert frame.T_map_cam[0, 3] == pytest.approx(0.75)

"""A ROS 2 robot as rmw_zenoh puts its camera topics on zenoh, for the ROS 2 bridge's tests
(tests/integration/test_ros2_bridge.py, tests/stack/test_ros2_stack.py): CDR payloads serialised
by rosbags (tests/ros_messages.py) on ``<domain>/<topic>/<DDS type>/<RIHS01 hash>`` (or
zenoh-bridge-ros2dds's ``<topic>``), each put with rmw_zenoh's attachment.

Its publishers are RELIABLE + KEEP_ALL ones, which rmw_zenoh declares reliable with congestion
control BLOCK (``PublisherData::make``, rmw_publisher_data.cpp); any other QoS is DROP, and a
burst of images may then be dropped on the way under load, never reaching the bridge.

/tf_static is TRANSIENT_LOCAL (robot_state_publisher, static_transform_publisher: depth 1), which
rmw_zenoh publishes with zenoh-ext's AdvancedPublisher: a cache of the last ``depth`` samples
(which a late subscriber's history query reads) and ``publisher_detection`` (a liveliness token,
for late-joiner detection); rmw_zenoh's sample-miss heartbeat, which only a subscriber with
recovery uses, is left out. A cache needs the session's timestamping: :func:`robot_session`."""

from __future__ import annotations

import os

import numpy as np
import zenoh
from zenoh.ext import CacheConfig, declare_advanced_publisher

from fusemap.runtime.bus import wait_for
from fusemap.runtime.ros2 import TF, attachment, topic_key, typestore
from fusemap.types.units import depth_to_units
from tests.ros_messages import (CAMERA_INFO, COMPRESSED, IMAGE, ODOMETRY, POSE_STAMPED, Messages, compressed_colour,
                                compressed_depth)

RGB, DEPTH, INFO = "/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw", "/camera/color/camera_info"
POSE, ODOM = "/camera/pose", "/odom"
OPTICAL = "camera_color_optical_frame"
BASE = "base_link"


def _posed(rotvec, t) -> np.ndarray:
    from scipy.spatial.transform import Rotation  # lazy: scipy, the mount's rotations

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


#: a RealSense on a robot as its URDF puts it on /tf_static: base_link -> camera_link (0.2 m ahead,
#: 0.5 m up, pitched down 0.1 rad) -> camera_color_optical_frame (z forward, x right, y down)
MOUNT = [(BASE, "camera_link", _posed([0.0, 0.1, 0.0], [0.2, 0.0, 0.5])),
         ("camera_link", OPTICAL, _posed([-np.pi / 2, 0.0, -np.pi / 2], [0.0, -0.015, 0.0]))]
#: the pose topic of each of the bridge's pose types, and its message type
POSE_TOPICS = {"pose_stamped": (POSE, POSE_STAMPED), "odometry": (ODOM, ODOMETRY), "tf": ("/tf", TF)}
TS = typestore()
M = Messages(TS)
#: the topics the robot publishes TRANSIENT_LOCAL, and their depth (KEEP_LAST)
TRANSIENT_LOCAL = {"/tf_static": 1}


def robot_session(config):
    """A session of the robot (a BusConfig's): timestamping on, as rmw_zenoh's configuration has
    it (an AdvancedPublisher's cache needs it)."""
    c = config.zenoh_config()
    c.insert_json5("timestamping/enabled", "true")
    return zenoh.open(c)


class Robot:
    """The robot's camera: ``colour`` ``rgb8`` (an Image) or ``png`` / ``jpeg`` (a CompressedImage
    on ``<colour topic>/compressed``, as image_transport names it), ``depth`` ``16UC1`` (an Image,
    mm) or ``16UC1 png``, ``16UC1 rvl``, ``32FC1 png`` ... (compressedDepth on ``<depth
    topic>/compressedDepth``); the pose of ``pose`` (a key of :data:`POSE_TOPICS`), of the
    camera's optical frame or, ``base`` true, of :data:`BASE` (an Odometry's child frame, a
    PoseStamped's ``ros2_pose_frame``), the camera mounted on it by :data:`MOUNT` on /tf_static
    (:meth:`mount`). The publishers of those topics and CameraInfo (and /tf_static with
    ``base``) are declared at once; :meth:`publisher` declares others (``/tf``) when first used."""

    def __init__(self, session, pose: str = "pose_stamped", colour: str = "rgb8", depth: str = "16UC1",
                 domain: int = 0, key_format: str = "rmw_zenoh", base: bool = False):
        self.session, self.domain, self.key_format, self.base = session, domain, key_format, base
        self.pose_kind, self.colour, self.depth = pose, colour, depth
        self.sequence, self.gid = 0, os.urandom(16)
        self.publishers = {}                        # topic -> (publisher, message type)
        self.sent = {}                              # topic -> messages put
        self.rgb_topic = RGB + ("" if colour == "rgb8" else "/compressed")
        self.depth_topic = DEPTH + ("" if " " not in depth else "/compressedDepth")
        self.pose_topic, pose_type = POSE_TOPICS[pose]
        for topic, msgtype in ((INFO, CAMERA_INFO), (self.rgb_topic, IMAGE if colour == "rgb8" else COMPRESSED),
                               (self.depth_topic, IMAGE if " " not in depth else COMPRESSED),
                               (self.pose_topic, pose_type), *([("/tf_static", TF)] if base else [])):
            self.publisher(topic, msgtype)

    def bridge_settings(self) -> dict:
        """The ROS 2 bridge's settings (overrides) that read this robot's topics."""
        return {"ros2_rgb_topic": self.rgb_topic, "ros2_rgb_type": "image" if self.colour == "rgb8" else "compressed",
                "ros2_depth_topic": self.depth_topic, "ros2_depth_type": "image" if " " not in self.depth else "compressed",
                "ros2_pose_type": self.pose_kind, "ros2_pose_topic": self.pose_topic,
                "ros2_key_format": self.key_format, "ros2_domain_id": self.domain,
                **({"ros2_pose_frame": BASE} if self.base and self.pose_kind == "pose_stamped" else {})}

    def publisher(self, topic: str, msgtype: str):
        """The topic's publisher, declared when first asked for: an AdvancedPublisher with a cache
        of :data:`TRANSIENT_LOCAL`'s depth and publisher detection for those topics (a session of
        :func:`robot_session`), a plain one otherwise."""
        if topic not in self.publishers:
            key = topic_key(self.domain, topic, msgtype, TS.hash_rihs01(msgtype), self.key_format)
            qos = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            if topic in TRANSIENT_LOCAL:
                publisher = declare_advanced_publisher(self.session, key, cache=CacheConfig(TRANSIENT_LOCAL[topic]),
                                                       publisher_detection=True, **qos)
            else:
                publisher = self.session.declare_publisher(key, **qos)
            self.publishers[topic] = (publisher, msgtype)
        return self.publishers[topic][0]

    def matched(self) -> bool:
        """Whether a subscriber of every topic published on (the bridge's) is known to the router
        (the TRANSIENT_LOCAL ones aside: an AdvancedPublisher tells nothing of its subscribers, and
        a late subscriber reads its cache anyway)."""
        return all(p.matching_status.matching for t, (p, _) in self.publishers.items() if t not in TRANSIENT_LOCAL)

    def wait_matched(self, timeout: float = 20.0) -> None:
        assert wait_for(self.matched, timeout), "the bridge's subscribers did not show"

    def put(self, topic: str, msg=None, raw: bytes | None = None) -> None:
        """``msg`` (of the topic's declared type) in CDR, or the bytes ``raw``, on ``topic``."""
        publisher, msgtype = self.publishers[topic]
        self.sequence += 1
        self.sent[topic] = self.sent.get(topic, 0) + 1
        payload = raw if raw is not None else bytes(TS.serialize_cdr(msg, msgtype))
        publisher.put(payload, attachment=attachment(self.sequence, 0, self.gid))

    def image(self, topic: str, stamp: float, pixels: np.ndarray, encoding: str) -> None:
        """A raw sensor_msgs/Image on ``topic`` (one declared as an Image)."""
        self.put(topic, M.image(stamp, OPTICAL, pixels, encoding))

    def colour_image(self, stamp: float, rgb: np.ndarray) -> None:
        """(H, W, 3) uint8 RGB on the colour topic, as its ``colour`` says."""
        if self.colour == "rgb8":
            self.image(self.rgb_topic, stamp, rgb, "rgb8")
        else:
            self.put(self.rgb_topic, M.compressed(stamp, OPTICAL, *compressed_colour(rgb, self.colour)))

    def depth_image(self, stamp: float, depth_m: np.ndarray) -> None:
        """(H, W) metres on the depth topic, as its ``depth`` says (16UC1: millimetres)."""
        encoding, _, codec = self.depth.partition(" ")
        pixels = depth_to_units(depth_m, 1000.0) if encoding == "16UC1" else np.asarray(depth_m, np.float32)
        if not codec:
            self.image(self.depth_topic, stamp, pixels, encoding)
        else:
            self.put(self.depth_topic, M.compressed(stamp, OPTICAL, *compressed_depth(pixels, encoding, codec)))

    def camera_info(self, stamp: float, K, width: int, height: int) -> None:
        self.put(INFO, M.camera_info(stamp, OPTICAL, K, width, height))

    def pose(self, stamp: float, T) -> None:
        """The camera's pose in the map at ``stamp`` on the pose topic (tf: map -> the optical
        frame; ``base``: the pose of the base it is mounted on, T @ inverse(T_base_cam))."""
        frame = BASE if self.base else OPTICAL
        if self.base:
            T = np.asarray(T) @ np.linalg.inv(MOUNT[0][2] @ MOUNT[1][2])
        if self.pose_kind == "tf":
            self.tf(stamp, "map", frame, T)
        elif self.pose_kind == "odometry":
            self.put(self.pose_topic, M.odometry(stamp, "map", frame, T))
        else:
            self.put(self.pose_topic, M.pose_stamped(stamp, "map", T))

    def mount(self, stamp: float = 0.0) -> None:
        """:data:`MOUNT`'s edges on /tf_static, in one TFMessage (as robot_state_publisher puts them)."""
        self.publisher("/tf_static", TF)
        self.put("/tf_static", M.tf(stamp, MOUNT))

    def tf(self, stamp: float, parent: str, child: str, T, static: bool = False) -> None:
        topic = "/tf_static" if static else "/tf"
        self.publisher(topic, TF)
        self.put(topic, M.tf(stamp, [(parent, child, T)]))

    def frame(self, f, stamp: float | None = None) -> None:
        """One camera frame as a RealSense driver publishes it (at ``stamp``, default the
        frame's): CameraInfo, the pose 1 ms either side, colour, and its aligned depth 3 ms earlier."""
        stamp = f.stamp if stamp is None else stamp
        h, w = f.depth.shape
        self.camera_info(stamp, f.K, w, h)
        self.pose(stamp - 0.001, f.T_map_cam)
        self.pose(stamp + 0.001, f.T_map_cam)
        self.colour_image(stamp, f.rgb)
        self.depth_image(stamp - 0.003, f.depth)

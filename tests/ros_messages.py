"""ROS messages built with rosbags' typestores, for the tests that write bags
(tests/unit/sequence/test_rosbag.py) and that play a robot (tests/ros_robot.py,
tests/unit/runtime/test_ros2.py): one builder per message type, ROS 1 or ROS 2, image_transport's
compressed colour and compressed_depth_image_transport's compressedDepth payloads encoded as
their publishers encode them."""

from __future__ import annotations

import struct
import tempfile
from pathlib import Path

import numpy as np

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF2 = "tf2_msgs/msg/TFMessage"
#: compressed_depth_image_transport's defaults: depth_max (m) and depth_quantization
DEPTH_MAX, DEPTH_QUANTIZATION = 10.0, 100.0


class Messages:
    """Messages of ``typestore``'s types; ``ros1``: ROS 1's field names (a header's seq, CameraInfo's K)."""

    def __init__(self, typestore, ros1: bool = False):
        self.ts, self.ros1 = typestore, ros1

    def t(self, name: str):
        return self.ts.types[name]

    def header(self, stamp: float, frame_id: str):
        sec = int(np.floor(stamp))
        time = self.t("builtin_interfaces/msg/Time")(sec=sec, nanosec=int(round((stamp - sec) * 1e9)))
        kw = {"seq": 0} if self.ros1 else {}
        return self.t("std_msgs/msg/Header")(stamp=time, frame_id=frame_id, **kw)

    def image(self, stamp: float, frame_id: str, pixels: np.ndarray, encoding: str):
        pixels = np.ascontiguousarray(pixels)
        h, w = pixels.shape[:2]
        return self.t(IMAGE)(header=self.header(stamp, frame_id), height=h, width=w, encoding=encoding,
                             is_bigendian=0, step=pixels.nbytes // h, data=pixels.view(np.uint8).reshape(-1))

    def compressed(self, stamp: float, frame_id: str, data: bytes, fmt: str):
        return self.t(COMPRESSED)(header=self.header(stamp, frame_id), format=fmt, data=np.frombuffer(data, np.uint8))

    def camera_info(self, stamp: float, frame_id: str, K, width: int, height: int):
        ROI = self.t("sensor_msgs/msg/RegionOfInterest")
        K = np.asarray(K, np.float64)
        k, d, r, p = ("K", "D", "R", "P") if self.ros1 else ("k", "d", "r", "p")
        fields = {k: K.reshape(-1), d: np.zeros(5), r: np.eye(3).reshape(-1),
                  p: np.hstack([K, np.zeros((3, 1))]).reshape(-1)}
        return self.t(CAMERA_INFO)(
            header=self.header(stamp, frame_id), height=height, width=width, distortion_model="plumb_bob",
            binning_x=0, binning_y=0, roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            **fields)

    def pose(self, T):
        """(geometry_msgs Point, Quaternion) of a 4x4 pose."""
        from scipy.spatial.transform import Rotation  # lazy: scipy, the quaternion of a test pose

        x, y, z, w = Rotation.from_matrix(np.asarray(T)[:3, :3]).as_quat()
        return (self.t("geometry_msgs/msg/Point")(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                self.t("geometry_msgs/msg/Quaternion")(x=x, y=y, z=z, w=w))

    def pose_stamped(self, stamp: float, frame_id: str, T):
        position, orientation = self.pose(T)
        return self.t(POSE_STAMPED)(header=self.header(stamp, frame_id),
                                    pose=self.t("geometry_msgs/msg/Pose")(position=position, orientation=orientation))

    def odometry(self, stamp: float, frame_id: str, child: str, T):
        position, orientation = self.pose(T)
        pose = self.t("geometry_msgs/msg/PoseWithCovariance")(
            pose=self.t("geometry_msgs/msg/Pose")(position=position, orientation=orientation), covariance=np.zeros(36))
        zero = self.t("geometry_msgs/msg/Vector3")(x=0.0, y=0.0, z=0.0)
        twist = self.t("geometry_msgs/msg/TwistWithCovariance")(
            twist=self.t("geometry_msgs/msg/Twist")(linear=zero, angular=zero), covariance=np.zeros(36))
        return self.t(ODOMETRY)(header=self.header(stamp, frame_id), child_frame_id=child, pose=pose, twist=twist)

    def tf(self, stamp: float, edges, msgtype: str = TF2):
        """A TFMessage (``msgtype``: ROS 1's tf/msg/tfMessage too) of ``edges``, (parent, child,
        T_parent_child) triples."""
        out = []
        for parent, child, T in edges:
            p, q = self.pose(T)
            out.append(self.t("geometry_msgs/msg/TransformStamped")(
                header=self.header(stamp, parent), child_frame_id=child,
                transform=self.t("geometry_msgs/msg/Transform")(
                    translation=self.t("geometry_msgs/msg/Vector3")(x=p.x, y=p.y, z=p.z), rotation=q)))
        return self.t(msgtype)(transforms=out)


def compressed_colour(rgb: np.ndarray, codec: str = "png") -> tuple[bytes, str]:
    """(data, format) of a colour CompressedImage as image_transport's compressed publisher puts
    it (format ``"rgb8; png compressed bgr8"``): (H, W, 3) uint8 RGB as a PNG or JPEG file
    (written by open3d, as FuseMap writes colour)."""
    from fusemap.sequence.images import write_rgb

    with tempfile.TemporaryDirectory(prefix="fusemap-test-") as folder:
        path = Path(folder) / f"colour.{'png' if codec == 'png' else 'jpg'}"
        write_rgb(path, np.ascontiguousarray(rgb, dtype=np.uint8))
        return path.read_bytes(), f"rgb8; {codec} compressed bgr8"


def png16(image: np.ndarray) -> bytes:
    """A 16-bit gray PNG of (H, W) uint16 (written by open3d, as FuseMap writes depth)."""
    from fusemap.sequence.images import write_gray16

    with tempfile.TemporaryDirectory(prefix="fusemap-test-") as folder:
        path = Path(folder) / "depth.png"
        write_gray16(path, np.ascontiguousarray(image, dtype=np.uint16))
        return path.read_bytes()


def inverse_depth(depth_m: np.ndarray, depth_max: float = DEPTH_MAX,
                  quantization: float = DEPTH_QUANTIZATION) -> tuple[np.ndarray, float, float]:
    """compressed_depth_image_transport's 32FC1 quantisation: (v (H, W) uint16, A, B) with
    A = z0 (z0 + 1), B = 1 - A / depth_max, v = A / d + B truncated where 0 < d < depth_max, else 0."""
    a = np.float32(quantization * (quantization + 1.0))
    b = np.float32(1.0 - a / np.float32(depth_max))
    d = np.asarray(depth_m, np.float32)
    ok = np.isfinite(d) & (d > 0) & (d < depth_max)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(ok, a / np.where(ok, d, 1) + b, 0)
    return v.astype(np.uint16), float(a), float(b)


def rvl(image: np.ndarray) -> bytes:
    """An (H, W) uint16 image as RVL, as compressed_depth_image_transport writes it: its width and
    height (uint32 little-endian), then runs of (zeros, nonzeros, each nonzero's zigzag-coded
    difference from the previous one), each number 3 bits a nibble lowest first with a high
    bit saying more follow, nibbles packed eight to a little-endian 32-bit word from the top."""
    h, w = image.shape
    flat = np.asarray(image, np.uint16).reshape(-1).tolist()
    nibbles = []

    def vle(value: int) -> None:
        while True:
            nibble, value = value & 7, value >> 3
            nibbles.append(nibble | (8 if value else 0))
            if not value:
                return

    i, previous = 0, 0
    while i < len(flat):
        start = i
        while i < len(flat) and flat[i] == 0:
            i += 1
        vle(i - start)
        start = i
        while i < len(flat) and flat[i] != 0:
            i += 1
        vle(i - start)
        for current in flat[start:i]:
            delta = current - previous
            vle((delta << 1) ^ (delta >> 31))
            previous = current
    nibbles += [0] * (-len(nibbles) % 8)
    words = [int("".join(f"{n:x}" for n in nibbles[k:k + 8]), 16) for k in range(0, len(nibbles), 8)]
    return struct.pack("<II", w, h) + struct.pack(f"<{len(words)}I", *words)


def compressed_depth(depth: np.ndarray, encoding: str, codec: str = "png") -> tuple[bytes, str]:
    """(data, format) of a compressedDepth CompressedImage: ``depth`` uint16 millimetres for
    16UC1, float32 metres for 32FC1 (quantised as :func:`inverse_depth`); ``codec`` png or rvl."""
    encode = rvl if codec == "rvl" else png16
    if encoding == "16UC1":
        fmt = "16UC1; compressedDepth" + (" rvl" if codec == "rvl" else "")
        return struct.pack("<iff", 0, 0.0, 0.0) + encode(depth), fmt
    v, a, b = inverse_depth(depth)
    return struct.pack("<iff", 0, a, b) + encode(v), f"32FC1; compressedDepth {codec}"

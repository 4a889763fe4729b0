"""ROS bags as sequences: a ROS 1 ``.bag`` file, a ROS 2 bag folder (``metadata.yaml`` with
SQLite 3 or MCAP storage) or a ROS 2 storage file alone (``.mcap``, ``.db3``), read with
``rosbags`` (pure Python; no ROS installation).

What is read::

    colour   sensor_msgs/msg/Image, encoding rgb8, bgr8, rgba8, bgra8 or mono8, or
             sensor_msgs/msg/CompressedImage, JPEG or PNG
    depth    sensor_msgs/msg/Image, 16UC1 (millimetres) or 32FC1 (metres; NaN = no return), or
             sensor_msgs/msg/CompressedImage of compressed_depth_image_transport (format
             "16UC1; compressedDepth [png]" or "32FC1; ...": a 12-byte header, int32 format and
             float32 depthParam A, B, then a 16-bit PNG of millimetres, or of 32FC1's quantised
             inverse depth v, depth = A / (v - B), v = 0 none; "compressedDepth rvl": RVL instead of PNG),
             registered to the colour image (same size and K)
    camera   sensor_msgs/msg/CameraInfo: K of its first message
    pose     geometry_msgs/msg/PoseStamped or nav_msgs/msg/Odometry (a frame in the map: the
             camera's, or ``pose_frame`` / the Odometry's ``child_frame_id``, composed with tf's
             chain from it to the camera frame, T_map_cam = T_map_base @ T_base_cam), or tf
             (tf2_msgs/msg/TFMessage on /tf and /tf_static, ROS 1's tf/msg/tfMessage too): the
             chain from ``world_frame`` to ``camera_frame``

Topics are named by the options ``rgb_topic``, ``depth_topic``, ``info_topic`` and
``pose_topic``, or detected when the bag has exactly one candidate of a kind (an Image topic is
a colour or a depth candidate by its first message's encoding, a CompressedImage topic a colour
one unless its format says compressedDepth, then a depth one; of several CameraInfo topics the
one beside the colour topic, ``<namespace>/camera_info``, is taken). Poses come from tf when
``pose_topic`` names a tf topic, when ``camera_frame`` or ``world_frame`` is given (and
``pose_frame`` is not), or when the bag has /tf and no PoseStamped or Odometry topic.
``camera_frame`` defaults to the colour images' ``header.frame_id``, ``world_frame`` to the
root of the tf tree above it. A bag with no pose source is refused, unless ``poses_required`` is
False (the source service's ``options.poses: "odometry"``, which estimates the poses): then every
frame's ``T_map_cam`` is the identity and ``metadata["poses"]`` is ``"none"``.

Every stamp is the message's ``header.stamp`` (the bag's receive time where a header stamp is
0). Colour and depth are paired as TUM's ``associate.py`` pairs them (:func:`associate`,
``max_difference`` 0.02 s); each pose is interpolated at the colour stamp (translation linearly,
rotation by slerp; every tf edge on the chain separately, /tf_static edges constant). Colour
frames without a depth image within ``max_difference`` or outside the pose stamps' span (no
extrapolation) are dropped (``dropped`` counts them).

Opening reads the bag once (every message of the chosen topics is decoded, the images then
forgotten) so that a bad message is found before a long run; frames are read one at a time
afterwards, each by its place in the bag.
"""

from __future__ import annotations

import contextlib
import os
import posixpath
import struct
import tempfile
import threading
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusemap.ops.geometry import GeometryError, check_intrinsics, check_pose
from fusemap.sequence.base import Sequence, as_within
from fusemap.sequence.errors import SequenceError
from fusemap.sequence.images import JPEG_SIGNATURE, PNG_SIGNATURE, read_gray16, read_rgb
from fusemap.sequence.tum import MAX_DIFFERENCE, associate
from fusemap.types.classes import CLASS_LIST
from fusemap.types.frame import Frame
from fusemap.types.units import depth_to_m

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
POSE_TYPES = (POSE_STAMPED, ODOMETRY)
#: colour encodings: (channels, the channel order that gives RGB)
COLOUR_ENCODINGS = {"rgb8": (3, [0, 1, 2]), "bgr8": (3, [2, 1, 0]), "rgba8": (4, [0, 1, 2]),
                    "bgra8": (4, [2, 1, 0]), "mono8": (1, [0, 0, 0])}
DEPTH_ENCODINGS = {"16UC1": np.dtype("<u2"), "32FC1": np.dtype("<f4")}
#: a CompressedImage's format names its codec: "jpeg", "png", "rgb8; jpeg compressed bgr8"
CODECS = ("jpeg", "png")
#: compressed_depth_image_transport's header before the image: the int32 compression format
#: (0, INV_DEPTH) and the float32 depthParam[2] (32FC1's quantisation A, B), little-endian
DEPTH_HEADER = struct.Struct("<iff")
#: the largest RVL image read (its size is in the message: a bound on what a bad one allocates)
RVL_MAX_PIXELS = 4096 * 4096
METADATA_FILE = "metadata.yaml"
#: the files that are bags by themselves: ROS 1, and ROS 2's storage without its metadata.yaml
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def frame_name(frame_id: str) -> str:
    """A tf frame id without ROS 1's leading slash."""
    return frame_id.lstrip("/")


@dataclass
class _Image:
    stamp: float
    time: int          # the bag's receive time, ns: where the message is
    nth: int           # which message of its topic at that receive time
    width: int         # a CompressedImage's: its topic's first image's (decoded at open)
    height: int
    encoding: str      # an Image's encoding; "compressed" for a colour CompressedImage, "compressedDepth"
    index: int = 0     # which message of its topic (errors name it)


def _codec(msg) -> str | None:
    """"jpeg" or "png" for a CompressedImage whose format names one (not compressedDepth)."""
    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt:
        return None
    return next((c for c in CODECS if c in fmt), None)


def depth_codec(msg) -> tuple[str, str] | None:
    """(encoding, codec: "png", "rvl" or what else it names) of a compressedDepth CompressedImage
    (compressed_depth_image_transport's format ``"16UC1; compressedDepth"``, ``"32FC1;
    compressedDepth png"``, ``"...; compressedDepth rvl"``); None for another format."""
    encoding, _, rest = str(msg.format).partition(";")
    words = rest.lower().split()
    if "compresseddepth" not in words:
        return None
    after = words[words.index("compresseddepth") + 1:]
    return encoding.strip(), after[0] if after else "png"


def _depth_payload(msg) -> tuple[str, str, float, float, bytes, tuple[int, int]]:
    """(encoding, codec, A, B, image bytes, (width, height)) of a compressedDepth message, read off
    its header and its PNG's IHDR or RVL's size (nothing decoded); ValueError saying what is wrong."""
    encoding, codec = depth_codec(msg) or ("", "")
    if not codec:
        raise ValueError(f"has format {msg.format!r}, not compressedDepth")
    if encoding not in DEPTH_ENCODINGS:
        raise ValueError(f"has format {msg.format!r}: compressedDepth of {encoding!r}; one of "
                         f"{', '.join(DEPTH_ENCODINGS)} is read")
    data = np.asarray(msg.data, dtype=np.uint8).tobytes()
    if len(data) <= DEPTH_HEADER.size:
        raise ValueError(f"holds {len(data)} bytes, too few for compressedDepth's {DEPTH_HEADER.size}-byte "
                         "header and an image")
    _, a, b = DEPTH_HEADER.unpack_from(data)
    image = data[DEPTH_HEADER.size:]
    if codec not in ("png", "rvl"):
        raise ValueError(f"has format {msg.format!r}: compressedDepth {codec} is not supported (png and rvl are)")
    if encoding == "32FC1" and not (np.isfinite(a) and np.isfinite(b) and a > 0):
        raise ValueError(f"has compressedDepth quantisation A={a}, B={b}: A must be finite and positive")
    if codec == "rvl":
        if len(image) < 8:
            raise ValueError(f"holds {len(image)} bytes after its header, too few for RVL's width and height")
        width, height = struct.unpack_from("<II", image)
        if not 0 < width * height <= RVL_MAX_PIXELS:
            raise ValueError(f"holds an RVL image of {width}x{height}: 1 to {RVL_MAX_PIXELS} pixels are read")
        return encoding, codec, a, b, image, (width, height)
    if not image.startswith(PNG_SIGNATURE) or len(image) < 26 or image[12:16] != b"IHDR":
        raise ValueError(f"has format {msg.format!r} but holds no PNG image after its {DEPTH_HEADER.size}-byte "
                         "header")
    width, height, bits, colour = struct.unpack_from(">IIBB", image, 16)
    if (bits, colour) != (16, 0):
        raise ValueError(f"holds a PNG of {bits} bits, colour type {colour}; compressedDepth is 16-bit gray")
    return encoding, codec, a, b, image, (width, height)


def rvl_decode(data: bytes, n: int) -> np.ndarray:
    """``n`` uint16 pixels of an RVL stream (Wilson's run-length variable-length coding, as
    compressed_depth_image_transport writes it): little-endian 32-bit words read a nibble at a
    time from the top, each nibble 3 bits of a number (lowest first) and a high bit saying more
    follow; the numbers are runs of (zeros, nonzeros, then each nonzero pixel's zigzag-coded
    difference from the previous nonzero). ValueError where the stream ends early or overruns ``n``."""
    words = np.frombuffer(data[: len(data) // 4 * 4], dtype="<u4")
    nibbles = ((words[:, None] >> np.arange(28, -1, -4, dtype=np.uint32)) & 0xF).reshape(-1).astype(np.int64)
    ends = np.flatnonzero((nibbles & 8) == 0)              # the last nibble of each number
    if not len(ends):
        raise ValueError("holds an RVL stream of no whole number")
    nibbles = nibbles[: ends[-1] + 1]
    starts = np.concatenate([[0], ends[:-1] + 1])
    place = np.arange(len(nibbles)) - np.repeat(starts, ends - starts + 1)
    if place.max(initial=0) > 20:                          # 63 bits: no pixel count or difference is longer
        raise ValueError("holds an RVL number longer than 63 bits")
    numbers = np.add.reduceat((nibbles & 7) << (3 * place), starts).tolist()
    where = np.zeros(n, dtype=bool)                         # the nonzero pixels
    taken = np.zeros(len(numbers), dtype=bool)              # the numbers that are their differences
    i = done = 0
    while done < n:
        if i + 2 > len(numbers):
            raise ValueError(f"holds an RVL stream that ends after {done} of {n} pixels")
        zeros, nonzeros = numbers[i], numbers[i + 1]
        i, done = i + 2, done + zeros
        if done + nonzeros > n:
            raise ValueError(f"holds an RVL stream whose runs overrun its {n} pixels")
        if i + nonzeros > len(numbers):
            raise ValueError(f"holds an RVL stream that ends after {done + len(numbers) - i} of {n} pixels")
        where[done:done + nonzeros] = True
        taken[i:i + nonzeros] = True
        i, done = i + nonzeros, done + nonzeros
    zigzag = np.asarray(numbers, dtype=np.int64)[taken]
    out = np.zeros(n, dtype=np.uint16)
    out[where] = (np.cumsum((zigzag >> 1) ^ -(zigzag & 1)) & 0xFFFF).astype(np.uint16)
    return out


def _decode_file(data: bytes, suffix: str, read):
    """``read`` (an image reader of fusemap.sequence.images, open3d's) of ``data`` as a file."""
    with tempfile.TemporaryDirectory(prefix="fusemap-bag-") as folder:
        path = Path(folder) / f"image{suffix}"
        path.write_bytes(data)
        return read(path)


def compressed_depth_metres(msg) -> np.ndarray:
    """A compressedDepth CompressedImage as (H, W) float32 metres, 0 where there is no return:
    16UC1's PNG holds millimetres; 32FC1's holds quantised inverse depth v, depth = A / (v - B)
    with A, B from the header, v = 0 none. ValueError saying what is wrong."""
    encoding, codec, a, b, image, size = _depth_payload(msg)
    if codec == "rvl":
        raw = rvl_decode(image[8:], size[0] * size[1]).reshape(size[1], size[0])
    else:
        try:
            raw = _decode_file(image, ".png", lambda path: read_gray16(path, "compressedDepth"))
        except SequenceError as e:
            raise ValueError(f"holds a bad compressedDepth PNG: {e.problem}") from None
    if raw.shape[::-1] != size:
        raise ValueError(f"holds a PNG of {raw.shape[1]}x{raw.shape[0]}, its header says {size[0]}x{size[1]}")
    if encoding == "16UC1":
        return depth_to_m(raw, 1000.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.float32(a) / (raw.astype(np.float32) - np.float32(b))
    return np.where((raw > 0) & np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)


@contextlib.contextmanager
def _bag_errors(path: Path, doing: str):
    """rosbags' (and its storage libraries') errors as one SequenceError naming the bag."""
    try:
        yield
    except SequenceError:
        raise
    except Exception as e:          # rosbags raises ReaderError, AnyReaderError, SerdeError, apsw's and zstd's own
        text = str(e)               # which may name the bag's files by their full paths: a server's own
        for folder in {str(path.parent), str(path.resolve().parent)}:
            text = text.replace(folder.rstrip(os.sep) + os.sep, "")
        raise SequenceError(path, f"cannot read the bag ({doing}): {type(e).__name__}: {text}") from None


def _stamp(msg, time_ns: int) -> float:
    s = msg.header.stamp
    stamp = int(s.sec) + int(s.nanosec) * 1e-9
    return stamp if stamp != 0 else time_ns * 1e-9


def _quat(q) -> list[float]:
    return [float(q.x), float(q.y), float(q.z), float(q.w)]


def _xyz(v) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


class PoseTrack:
    """Poses sampled at stamps, interpolated between them (translation linear, rotation slerp).

    ``stamps`` (n,) seconds, ``t`` (n, 3), ``q`` (n, 4) quaternions x, y, z, w; samples with the
    same stamp keep the last. ``static`` tracks hold one pose for every stamp.
    """

    def __init__(self, stamps, t, q, where: str, static: bool = False):
        from scipy.spatial.transform import Rotation, Slerp  # lazy: scipy, only bags interpolate poses

        stamps = np.asarray(stamps, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
        bad = ~np.isfinite(q).all(1) | (np.linalg.norm(q, axis=1) < 1e-6) | ~np.isfinite(t).all(1)
        if bad.any():
            raise SequenceError(None, f"{where}: pose {int(np.argmax(bad))} has a zero or non-finite "
                                      "quaternion or translation")
        order = np.argsort(stamps, kind="stable")
        stamps, t, q = stamps[order], t[order], q[order]
        last = np.append(stamps[1:] != stamps[:-1], True)      # the last sample of each stamp
        self.stamps, self.t = stamps[last], t[last]
        self.rotations = Rotation.from_quat(q[last])
        self.static = static
        self._slerp = Slerp(self.stamps, self.rotations) if len(self.stamps) > 1 else None

    def at(self, stamps) -> tuple[np.ndarray, np.ndarray]:
        """(poses (m, 4, 4), valid (m,)): the pose at each stamp, valid inside the samples' span."""
        s = np.asarray(stamps, dtype=np.float64)
        T = np.tile(np.eye(4), (len(s), 1, 1))
        if self.static:
            T[:, :3, :3] = self.rotations[-1].as_matrix()
            T[:, :3, 3] = self.t[-1]
            return T, np.ones(len(s), dtype=bool)
        valid = (s >= self.stamps[0]) & (s <= self.stamps[-1])
        inside = s[valid]
        if len(inside):
            if self._slerp is None:
                R = np.tile(self.rotations.as_matrix()[0], (len(inside), 1, 1))
            else:
                R = self._slerp(inside).as_matrix()
            T[valid, :3, :3] = R
            T[valid, :3, 3] = np.stack([np.interp(inside, self.stamps, self.t[:, k]) for k in range(3)], 1)
        return T, valid


class TfTree:
    """tf edges (parent -> child), each a :class:`PoseTrack` of the child frame in its parent."""

    def __init__(self, edges: dict[tuple[str, str], PoseTrack], where: str):
        self.edges = edges
        self.where = where
        self.parent: dict[str, str] = {}
        for parent, child in edges:
            if child in self.parent and self.parent[child] != parent:
                raise SequenceError(None, f"{where}: frame {child!r} has two parents, "
                                          f"{self.parent[child]!r} and {parent!r}")
            self.parent[child] = parent

    def frames(self) -> set[str]:
        return set(self.parent) | set(self.parent.values())

    def up(self, frame: str) -> list[str]:
        """``frame`` and its ancestors up to the root."""
        path, seen = [frame], {frame}
        while path[-1] in self.parent:
            nxt = self.parent[path[-1]]
            if nxt in seen:
                raise SequenceError(None, f"{self.where}: tf has a loop through {nxt!r}")
            path.append(nxt)
            seen.add(nxt)
        return path

    def root(self, frame: str) -> str:
        return self.up(frame)[-1]

    def chain(self, world: str, camera: str, stamps) -> tuple[np.ndarray, np.ndarray]:
        """(T_world_camera (m, 4, 4), valid (m,)) at each stamp, every edge interpolated."""
        known = self.frames()
        for name, frame in (("camera_frame", camera), ("world_frame", world)):
            if frame not in known:
                raise SequenceError(None, f"{self.where}: tf has no frame {frame!r} ({name}); its frames: "
                                          f"{', '.join(sorted(known)) or 'none'}")
        cam_up, world_up = self.up(camera), self.up(world)
        common = next((f for f in cam_up if f in world_up), None)
        if common is None:
            raise SequenceError(None, f"{self.where}: the tf chain from {world!r} to {camera!r} never "
                                      f"connects ({camera!r} reaches {' -> '.join(cam_up)}; {world!r} "
                                      f"reaches {' -> '.join(world_up)})")
        n = len(np.asarray(stamps))
        valid = np.ones(n, dtype=bool)

        def down(path: list[str]) -> np.ndarray:      # T_common_frame along path[0] .. common
            nonlocal valid
            T = np.tile(np.eye(4), (n, 1, 1))
            for child in path[:path.index(common)]:
                E, ok = self.edges[(self.parent[child], child)].at(stamps)
                T = E @ T
                valid &= ok
            return T

        T_common_cam, T_common_world = down(cam_up), down(world_up)
        return np.linalg.inv(T_common_world) @ T_common_cam, valid


class RosbagSequence(Sequence):
    """A ROS 1 bag file or ROS 2 bag folder (see the module docstring). ``within`` (a folder)
    refuses a bag any of whose files resolves outside it (symbolic links followed)."""

    layout = "rosbag"

    def __init__(self, path: str | Path, rgb_topic: str | None = None, depth_topic: str | None = None,
                 info_topic: str | None = None, pose_topic: str | None = None, camera_frame: str | None = None,
                 world_frame: str | None = None, pose_frame: str | None = None, max_difference: float = MAX_DIFFERENCE,
                 name: str | None = None, class_list=CLASS_LIST, poses_required: bool = True, within=None):
        from rosbags.highlevel import AnyReader  # lazy: rosbags, only the source service and the CLI read bags

        root = Path(path)
        self.within = guard = as_within(within)
        if not root.exists():
            raise SequenceError(root, "no such bag")
        if root.is_file():
            guard.check_now(root, "bag file")
        else:                      # rosbags reads the files metadata.yaml names, by name, in the folder
            guard.folder(root, "bag folder")
            with _bag_errors(root, "listing its folder"):
                names = sorted(p.name for p in root.iterdir())
            for n in names:
                guard.check_now(root / n, "bag file")
        with _bag_errors(root, "opening it"):
            reader = AnyReader([root])
            reader.open()
        self._reader, self._lock = reader, threading.Lock()
        self._finalizer = weakref.finalize(self, _close_quietly, reader)
        try:
            self._open(root, rgb_topic, depth_topic, info_topic, pose_topic, camera_frame, world_frame,
                       pose_frame, max_difference, name, class_list, poses_required)
        except BaseException:
            self.close()
            raise

    # -- opening --------------------------------------------------------------------------------

    def _open(self, root, rgb_topic, depth_topic, info_topic, pose_topic, camera_frame, world_frame,
              pose_frame, max_difference, name, class_list, poses_required=True):
        self.bag = root
        self._firsts: dict[str, object] = {}
        with _bag_errors(root, "listing its topics"):
            self._topics = {t: info for t, info in self._reader.topics.items()}
        rgb_topic = self._pick_image("colour", "rgb_topic", rgb_topic, COLOUR_ENCODINGS)
        depth_topic = self._pick_image("depth", "depth_topic", depth_topic, DEPTH_ENCODINGS)
        if depth_topic == rgb_topic:
            raise SequenceError(root, f"topic {rgb_topic} is both the colour and the depth topic: name the other "
                                      "one with rgb_topic or depth_topic")
        info_topic = self._pick_info(info_topic, rgb_topic)
        pose_kind, pose_topics = self._pick_pose(pose_topic, camera_frame, world_frame, pose_frame,
                                                 poses_required)
        self.topics = {"rgb": rgb_topic, "depth": depth_topic, "info": info_topic}
        if pose_kind != "none":
            self.topics["pose"] = ",".join(pose_topics)
        # a pose topic of another frame than the camera's (an Odometry's base_link): tf's edges to the camera
        mount = self._mount(pose_topics[0], rgb_topic, camera_frame, pose_frame) if pose_kind == "pose" else None
        mount_topics = [t for t in ("/tf", "/tf_static") if mount and t in self._of_type(TF_TYPES)]

        rgb, depth, infos, poses, tf_msgs = [], [], [], [], []
        by_topic = {rgb_topic: rgb, depth_topic: depth, info_topic: infos}
        by_topic.update({t: (tf_msgs if pose_kind == "tf" else poses) for t in pose_topics})
        by_topic.update({t: tf_msgs for t in mount_topics})
        counts: dict[tuple[str, int], int] = {}
        compressed_size = (0, 0)
        connections = [c for t in by_topic for c in self._topics[t].connections]
        with _bag_errors(root, "reading its messages"):
            for conn, time_ns, raw in self._reader.messages(connections=connections):
                topic = conn.topic
                try:
                    msg = self._reader.deserialize(raw, conn.msgtype)
                except Exception as e:
                    raise SequenceError(root, f"topic {topic}: message {len(by_topic[topic])} cannot be "
                                              f"decoded: {e}") from None
                if topic in (rgb_topic, depth_topic):
                    key = (topic, time_ns)
                    nth = counts[key] = counts.get(key, -1) + 1
                    index = len(by_topic[topic])
                    if conn.msgtype == COMPRESSED and topic == depth_topic:
                        try:
                            size = _depth_payload(msg)[-1]
                        except ValueError as e:
                            raise SequenceError(root, f"topic {topic}: message {index} {e}") from None
                        image = _Image(_stamp(msg, time_ns), time_ns, nth, *size, "compressedDepth", index)
                    elif conn.msgtype == COMPRESSED:
                        if _codec(msg) is None:
                            raise SequenceError(root, f"topic {topic}: message {len(by_topic[topic])} has "
                                                      f"format {msg.format!r}; jpeg or png is read")
                        if not by_topic[topic]:
                            compressed_size = self._decode(msg, topic, "its first message").shape[1::-1]
                        image = _Image(_stamp(msg, time_ns), time_ns, nth, *compressed_size, "compressed", index)
                    else:
                        image = _Image(_stamp(msg, time_ns), time_ns, nth, int(msg.width), int(msg.height),
                                       str(msg.encoding), index)
                    by_topic[topic].append(image)
                elif topic == info_topic:
                    if not infos:
                        infos.append(msg)
                elif pose_kind == "tf" or topic in mount_topics:
                    tf_msgs.append((topic, msg))
                else:
                    if mount and conn.msgtype == ODOMETRY and pose_frame is None and \
                            frame_name(str(msg.child_frame_id)) != mount[0]:
                        raise SequenceError(root, f"topic {topic}: message {len(poses)} is of child frame "
                                                  f"{frame_name(str(msg.child_frame_id))!r}, its first of "
                                                  f"{mount[0]!r}; name the frame with pose_frame")
                    pose = msg.pose.pose if conn.msgtype == ODOMETRY else msg.pose
                    poses.append((_stamp(msg, time_ns), _xyz(pose.position), _quat(pose.orientation)))
        colour_encodings = {**COLOUR_ENCODINGS, "compressed": None}
        depth_encodings = {**DEPTH_ENCODINGS, "compressedDepth": None}
        for topic, images, encodings in ((rgb_topic, rgb, colour_encodings), (depth_topic, depth, depth_encodings)):
            if not images:
                raise SequenceError(root, f"topic {topic}: holds no messages")
            for k, im in enumerate(images):
                if im.encoding not in encodings:
                    raise SequenceError(root, f"topic {topic}: message {k} has image encoding {im.encoding!r}; "
                                              f"one of {', '.join(e for e in encodings if 'compressed' not in e)} "
                                              "is read")
        if not infos:
            raise SequenceError(root, f"topic {info_topic}: holds no CameraInfo message")
        K, width, height = self._intrinsics(infos[0], info_topic, rgb)

        rgb_stamps = np.array([im.stamp for im in rgb])
        pairs = associate(rgb_stamps, np.array([im.stamp for im in depth]), 0.0, max_difference)
        if not pairs:
            raise SequenceError(root, f"no colour image on {rgb_topic} has a depth image on {depth_topic} "
                                      f"within {max_difference} s")
        stamps = rgb_stamps[[i for i, _ in pairs]]
        if pose_kind == "none":                       # no poses: identity, for odometry to replace
            T, valid, frames = np.tile(np.eye(4), (len(stamps), 1, 1)), np.ones(len(stamps), bool), {"poses": "none"}
        elif pose_kind == "tf":
            T, valid, frames = self._tf_poses(tf_msgs, pose_topics, camera_frame, world_frame, rgb[pairs[0][0]],
                                              rgb_topic, stamps)
        else:
            if not poses:
                raise SequenceError(root, f"topic {pose_topics[0]}: holds no poses")
            try:
                track = PoseTrack(*zip(*poses), where=f"topic {pose_topics[0]}")
            except SequenceError as e:
                raise SequenceError(root, e.problem) from None
            T, valid = track.at(stamps)
            frames = {}
            if mount:
                T_mount, ok = self._tf_chain(tf_msgs, mount_topics, *mount, stamps)
                T, valid = T @ T_mount, valid & ok
                frames = {"pose_frame": mount[0], "camera_frame": mount[1]}
        keep = [k for k in range(len(pairs)) if valid[k]]
        if not keep:
            raise SequenceError(root, f"no colour image on {rgb_topic} lies inside the span of the poses "
                                      f"({self.topics['pose']})")
        self._rgb, self._depth, self._stamps, poses_out = [], [], [], []
        for k in keep:
            i, j = pairs[k]
            c, d = rgb[i], depth[j]
            if (c.width, c.height) != (width, height):
                raise SequenceError(root, f"topic {rgb_topic}: message {i} is {c.width}x{c.height}, its "
                                          f"CameraInfo ({info_topic}) says {width}x{height}")
            if (d.width, d.height) != (c.width, c.height):
                raise SequenceError(root, f"topic {depth_topic}: message {j} is {d.width}x{d.height}, the "
                                          f"colour image it pairs with ({rgb_topic} message {i}) is "
                                          f"{c.width}x{c.height}; depth must be registered to colour")
            try:
                poses_out.append(check_pose(T[k]))
            except GeometryError as e:
                raise SequenceError(root, f"pose at {c.stamp:.6f} ({self.topics['pose']}): {e}") from None
            self._rgb.append(c)
            self._depth.append(d)
            self._stamps.append(c.stamp)
        self._T = np.asarray(poses_out)
        self.dropped = len(rgb) - len(keep)
        self._conn = {t: self._topics[t].connections for t in (rgb_topic, depth_topic)}
        metadata = {"source": "rosbag", "ros": 1 if root.suffix == ".bag" else 2, "topics": dict(self.topics),
                    "dropped": self.dropped, **frames}
        default = root.stem if root.is_file() else root.resolve().name
        super().__init__(root, name or default, width, height, K, class_list, metadata)

    def _of_type(self, types) -> list[str]:
        return sorted(t for t, info in self._topics.items() if info.msgtype in types)

    def _named(self, option: str, topic: str, types) -> str:
        if topic not in self._topics:
            raise SequenceError(self.bag, f"{option} {topic!r}: no such topic in the bag; its topics: "
                                          f"{', '.join(sorted(self._topics)) or 'none'}")
        msgtype = self._topics[topic].msgtype
        if msgtype not in types:
            raise SequenceError(self.bag, f"{option} {topic!r}: its messages are {msgtype}, not "
                                          f"{' or '.join(types)}")
        return topic

    def _first(self, topic: str):
        """The topic's first message (decoded once), or None."""
        if topic not in self._firsts:
            self._firsts[topic] = None
            with _bag_errors(self.bag, f"reading topic {topic}"):
                for conn, _, raw in self._reader.messages(connections=self._topics[topic].connections):
                    self._firsts[topic] = self._reader.deserialize(raw, conn.msgtype)
                    break
        return self._firsts[topic]

    def _pick_image(self, kind: str, option: str, topic: str | None, encodings) -> str:
        colour = kind == "colour"
        types = (IMAGE, COMPRESSED)
        if topic is not None:
            return self._named(option, topic, types)
        candidates, others = [], []
        for t in self._of_type(types):
            first = self._first(t)
            if first is None:
                continue
            if self._topics[t].msgtype == COMPRESSED:
                if (_codec(first) if colour else depth_codec(first)) is not None:
                    candidates.append(t)
                else:
                    others.append(f"{t} ({first.format})")
            elif str(first.encoding) in encodings:
                candidates.append(t)
            else:
                others.append(f"{t} ({first.encoding})")
        if len(candidates) == 1:
            return candidates[0]
        if not candidates:
            raise SequenceError(self.bag, f"no {kind} image topic: no {IMAGE} topic with encoding "
                                          f"{', '.join(encodings)} and no {COMPRESSED} topic in "
                                          + ("jpeg or png" if colour else "compressedDepth")
                                          + (f" (the bag has {', '.join(others)})" if others else ""))
        raise SequenceError(self.bag, f"several {kind} image topics ({', '.join(candidates)}): name one "
                                      f"with {option}")

    def _pick_info(self, topic: str | None, rgb_topic: str) -> str:
        if topic is not None:
            return self._named("info_topic", topic, (CAMERA_INFO,))
        candidates = self._of_type((CAMERA_INFO,))
        if len(candidates) == 1:
            return candidates[0]
        if not candidates:
            raise SequenceError(self.bag, f"no {CAMERA_INFO} topic: the intrinsics come from one "
                                          "(name it with info_topic)")
        beside = posixpath.join(posixpath.dirname(rgb_topic), "camera_info")
        if beside in candidates:
            return beside
        raise SequenceError(self.bag, f"several {CAMERA_INFO} topics ({', '.join(candidates)}) and none "
                                      f"is {beside}: name one with info_topic")

    def _pick_pose(self, topic, camera_frame, world_frame, pose_frame, required=True) -> tuple[str, list[str]]:
        """("pose" or "tf", the topics), or ("none", []) for a bag with no pose source when not ``required``."""
        tf_topics = self._of_type(TF_TYPES)
        static = [t for t in tf_topics if t == "/tf_static"]
        if topic is not None:
            self._named("pose_topic", topic, POSE_TYPES + TF_TYPES)
            if self._topics[topic].msgtype in TF_TYPES:
                if pose_frame is not None:
                    raise SequenceError(self.bag, f"pose_frame names the frame of a {POSE_STAMPED} or {ODOMETRY} "
                                                  f"topic; pose_topic {topic!r} is tf (name the frames with "
                                                  "camera_frame and world_frame)")
                return "tf", sorted({topic, *static})
            return "pose", [topic]
        candidates = self._of_type(POSE_TYPES)
        dynamic = "/tf" in tf_topics
        if pose_frame is not None and not candidates:
            raise SequenceError(self.bag, f"pose_frame names the frame of a {POSE_STAMPED} or {ODOMETRY} topic, "
                                          "and the bag has none")
        if (camera_frame is not None or world_frame is not None) and pose_frame is None:
            if not dynamic and not static:
                raise SequenceError(self.bag, "camera_frame/world_frame name tf frames, but the bag has no /tf "
                                              "or /tf_static topic")
            return "tf", [t for t in ("/tf", "/tf_static") if t in tf_topics]
        if len(candidates) == 1:
            return "pose", candidates
        if len(candidates) > 1:
            raise SequenceError(self.bag, f"several pose topics ({', '.join(candidates)}): name one with "
                                          "pose_topic")
        if dynamic:
            return "tf", [t for t in ("/tf", "/tf_static") if t in tf_topics]
        if not required:
            return "none", []
        raise SequenceError(self.bag, f"no pose source: no {POSE_STAMPED} or {ODOMETRY} topic and no /tf "
                                      "(name one with pose_topic; options.poses: \"odometry\" estimates them)")

    def _mount(self, pose_topic: str, rgb_topic: str, camera_frame, pose_frame) -> tuple[str, str] | None:
        """(the pose topic's frame, the camera's frame) where they differ, else None: the frame is
        ``pose_frame``, else an Odometry's ``child_frame_id`` (a PoseStamped's is the camera's);
        the camera's ``camera_frame``, else the colour images' ``header.frame_id``."""
        first = self._first(pose_topic)
        if pose_frame is not None:
            frame = frame_name(pose_frame)
        elif self._topics[pose_topic].msgtype == ODOMETRY and first is not None:
            frame = frame_name(str(first.child_frame_id))
        else:
            return None
        camera = frame_name(camera_frame) if camera_frame is not None else frame_name(
            str(self._first(rgb_topic).header.frame_id))
        if not frame or frame == camera:
            return None
        if not camera:
            raise SequenceError(self.bag, f"topic {pose_topic} gives frame {frame!r} and the images on {rgb_topic} "
                                          "carry no frame_id: name the camera's frame with camera_frame")
        if not {"/tf", "/tf_static"} & set(self._of_type(TF_TYPES)):
            raise SequenceError(self.bag, f"topic {pose_topic} gives frame {frame!r}, not the camera's {camera!r}, "
                                          f"and the bag has no /tf_static or /tf to take {frame!r} -> {camera!r} from")
        return frame, camera

    def _tf_chain(self, messages, topics, parent: str, child: str, stamps) -> tuple[np.ndarray, np.ndarray]:
        """(T_parent_child (m, 4, 4), valid (m,)) at each stamp along the tf ``messages`` of ``topics``."""
        tree = self._tf_tree(messages, topics)
        known = tree.frames()
        for frame in (parent, child):
            if frame not in known:
                raise SequenceError(self.bag, f"tf ({', '.join(topics)}) never connects the pose's frame {parent!r} "
                                              f"to the camera's {child!r}: it has no frame {frame!r}; its frames: "
                                              f"{', '.join(sorted(known))}")
        try:
            return tree.chain(parent, child, stamps)
        except SequenceError as e:
            raise SequenceError(self.bag, e.problem) from None

    def _tf_tree(self, messages, topics) -> TfTree:
        where = f"tf ({', '.join(topics)})"
        samples: dict[tuple[str, str], tuple[list, list, list, bool]] = {}
        for topic, msg in messages:
            for tr in msg.transforms:
                key = (frame_name(str(tr.header.frame_id)), frame_name(str(tr.child_frame_id)))
                entry = samples.setdefault(key, ([], [], [], topic == "/tf_static"))
                s = tr.header.stamp
                entry[0].append(int(s.sec) + int(s.nanosec) * 1e-9)
                entry[1].append(_xyz(tr.transform.translation))
                entry[2].append(_quat(tr.transform.rotation))
        if not samples:
            raise SequenceError(self.bag, f"{where}: holds no transforms")
        edges = {}
        for (parent, child), (s, t, q, static) in samples.items():
            try:
                edges[(parent, child)] = PoseTrack(s, t, q, f"{where} {parent} -> {child}", static=static)
            except SequenceError as e:
                raise SequenceError(self.bag, e.problem) from None
        try:
            return TfTree(edges, where)
        except SequenceError as e:
            raise SequenceError(self.bag, e.problem) from None

    def _intrinsics(self, info, topic: str, rgb: list[_Image]):
        k = getattr(info, "k", None)
        k = getattr(info, "K", None) if k is None else k
        try:
            K = check_intrinsics(np.asarray(k, dtype=np.float64).reshape(3, 3))
        except (GeometryError, ValueError, TypeError) as e:
            raise SequenceError(self.bag, f"topic {topic}: CameraInfo K is not a camera matrix: {e}") from None
        width, height = int(info.width), int(info.height)
        if width == 0 or height == 0:                 # not filled in: the colour images' size
            width, height = rgb[0].width, rgb[0].height
        return K, width, height

    def _tf_poses(self, messages, topics, camera_frame, world_frame, first_rgb: _Image, rgb_topic, stamps):
        tree = self._tf_tree(messages, topics)
        try:
            if camera_frame is None:
                camera_frame = frame_name(self._first(rgb_topic).header.frame_id)
                if not camera_frame:
                    raise SequenceError(None, f"topic {rgb_topic}: the images carry no frame_id; name the "
                                              "camera's tf frame with camera_frame")
            camera = frame_name(camera_frame)
            world = frame_name(world_frame) if world_frame is not None else (
                tree.root(camera) if camera in tree.frames() else camera)
            T, valid = tree.chain(world, camera, stamps)
        except SequenceError as e:
            raise SequenceError(self.bag, e.problem) from None
        return T, valid, {"camera_frame": camera, "world_frame": world}

    # -- frames ---------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._rgb)

    @property
    def stamps(self) -> np.ndarray:
        return np.asarray(self._stamps)

    def close(self) -> None:
        """Close the bag (frames cannot be read afterwards)."""
        self._finalizer()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _message(self, topic: str, image: _Image, index: int):
        if not self._finalizer.alive:
            raise SequenceError(self.bag, "the bag is closed")
        found = -1
        with self._lock, _bag_errors(self.bag, f"reading topic {topic} for frame {index}"):
            for conn, _, raw in self._reader.messages(connections=self._conn[topic], start=image.time,
                                                      stop=image.time + 1):
                found += 1
                if found == image.nth:
                    return self._reader.deserialize(raw, conn.msgtype)
        raise SequenceError(self.bag, f"topic {topic}: the message of frame {index} is gone from the bag")

    def _decode(self, msg, topic: str, which: str) -> np.ndarray:
        """A CompressedImage's (H, W, 3) uint8 RGB (:func:`colour_rgb`)."""
        try:
            return colour_rgb(msg)
        except ValueError as e:
            raise SequenceError(self.bag, f"topic {topic}: {which} {e}") from None

    def _pixels(self, msg, topic: str, index: int, dtype: np.dtype, channels: int) -> np.ndarray:
        try:
            return image_pixels(msg, dtype, channels)
        except ValueError as e:
            raise SequenceError(self.bag, f"topic {topic}: the message of frame {index} {e}") from None

    def _read_frame(self, i: int) -> Frame:
        c, d = self._rgb[i], self._depth[i]
        rgb_topic, depth_topic = self.topics["rgb"], self.topics["depth"]
        cm = self._message(rgb_topic, c, i)
        if c.encoding == "compressed":
            rgb = self._decode(cm, rgb_topic, f"the message of frame {i}")
            if rgb.shape[:2] != (self.height, self.width):
                raise SequenceError(self.bag, f"topic {rgb_topic}: the image of frame {i} is {rgb.shape[1]}x"
                                              f"{rgb.shape[0]}, the topic's first is {self.width}x{self.height}")
        else:
            try:
                rgb = colour_pixels(cm)
            except ValueError as e:
                raise SequenceError(self.bag, f"topic {rgb_topic}: the message of frame {i} {e}") from None
        dm = self._message(depth_topic, d, i)
        try:
            depth = depth_metres(dm)
        except ValueError as e:
            raise SequenceError(self.bag, f"topic {depth_topic}: message {d.index} (frame {i}) {e}") from None
        if depth.shape != (d.height, d.width):
            raise SequenceError(self.bag, f"topic {depth_topic}: message {d.index} (frame {i}) is "
                                          f"{depth.shape[1]}x{depth.shape[0]}, at opening {d.width}x{d.height}")
        return Frame(seq=i, stamp=self._stamps[i], rgb=rgb, depth=depth, K=np.array(self.K),
                     T_map_cam=self._T[i].copy())


def image_pixels(msg, dtype: np.dtype, channels: int) -> np.ndarray:
    """A sensor_msgs/Image's pixels as (H, W, channels) of ``dtype`` in this machine's byte order
    (its ``step`` and ``is_bigendian`` honoured); ValueError saying what is wrong."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < row or data.size < step * (h - 1) + row:
        raise ValueError(f"holds {data.size} bytes, too few for {w}x{h} {msg.encoding} with step {step}")
    rows = np.lib.stride_tricks.as_strided(data, (h, row), (step, 1))
    if dtype.itemsize > 1 and msg.is_bigendian:
        dtype = dtype.newbyteorder(">")
    return np.ascontiguousarray(rows).view(dtype).reshape(h, w, channels).astype(dtype.newbyteorder("="))


def colour_pixels(msg) -> np.ndarray:
    """A colour sensor_msgs/Image (:data:`COLOUR_ENCODINGS`) as (H, W, 3) uint8 RGB; ValueError
    for another encoding or too few bytes."""
    encoding = str(msg.encoding)
    if encoding not in COLOUR_ENCODINGS:
        raise ValueError(f"has image encoding {encoding!r}; one of {', '.join(COLOUR_ENCODINGS)} is read")
    channels, order = COLOUR_ENCODINGS[encoding]
    return np.ascontiguousarray(image_pixels(msg, np.dtype(np.uint8), channels)[:, :, order])


def colour_rgb(msg) -> np.ndarray:
    """A colour sensor_msgs/Image (``colour_pixels``), or a sensor_msgs/CompressedImage whose
    format names jpeg or png (image_transport's ``"rgb8; jpeg compressed bgr8"``), decoded as
    open3d as a folder's image files are), as (H, W, 3) uint8 RGB;
    ValueError saying what is wrong."""
    if not hasattr(msg, "format"):          # an Image (a CompressedImage has no encoding)
        return colour_pixels(msg)
    if _codec(msg) is None:
        raise ValueError(f"has format {str(msg.format)!r}; jpeg or png is read")
    data = np.asarray(msg.data, dtype=np.uint8).tobytes()
    suffix = ".png" if data.startswith(PNG_SIGNATURE) else ".jpg" if data.startswith(JPEG_SIGNATURE) else None
    if suffix is None:
        raise ValueError(f"has format {str(msg.format)!r} but holds no PNG or JPEG image")
    try:
        return _decode_file(data, suffix, read_rgb)
    except SequenceError as e:
        raise ValueError(f"holds a bad {suffix[1:].upper()} image: {e.problem}") from None


def depth_metres(msg) -> np.ndarray:
    """A depth sensor_msgs/Image (16UC1 millimetres, 32FC1 metres), or a compressedDepth
    sensor_msgs/CompressedImage (:func:`compressed_depth_metres`), as (H, W) float32 metres, 0
    where there is no return; ValueError for another encoding or too few bytes."""
    if hasattr(msg, "format"):              # a CompressedImage (an Image has no format)
        return compressed_depth_metres(msg)
    encoding = str(msg.encoding)
    if encoding not in DEPTH_ENCODINGS:
        raise ValueError(f"has image encoding {encoding!r}; one of {', '.join(DEPTH_ENCODINGS)} is read")
    raw = image_pixels(msg, DEPTH_ENCODINGS[encoding], 1)[:, :, 0]
    if encoding == "16UC1":
        return depth_to_m(raw, 1000.0)
    return np.where(np.isfinite(raw) & (raw > 0), raw, 0).astype(np.float32)


def _close_quietly(reader) -> None:
    with contextlib.suppress(Exception):
        reader.close()

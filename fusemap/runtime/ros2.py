"""ROS 2 over zenoh as rmw_zenoh puts it on the wire, and the camera frames a live job is made of.

Key expressions (rmw_zenoh_cpp, ``docs/design.md`` "Topic and Service name mapping to Zenoh key
expressions" and ``TopicInfo`` in ``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp``; docs/ros2.md
says which versions)::

    <domain_id>/<fully qualified topic name, leading and trailing '/' removed>/<DDS type name>/<type hash>
    0/camera/color/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_d31d41a9...

The topic name keeps its inner ``/`` in a data key (only the liveliness tokens under
``@ros2_lv`` mangle ``/`` to ``%``); the type name is the DDS one (``pkg::msg::dds_::Name_``);
the hash is REP-2016's ``RIHS01_<sha256>``, which differs between distributions when a message
definition changes, so :func:`topic_key` matches any hash by default. The payload is the
message in CDR (little-endian, with its 4-byte encapsulation header), decoded here with
``rosbags``' typestore; each put carries an attachment (:func:`attachment`: sequence number,
source timestamp, publisher GID), which a subscriber may ignore.

:class:`FrameAssembler` is the bridge's logic without I/O: feed it decoded messages (colour,
depth, CameraInfo, poses) and read back the frames they make. Colour is a sensor_msgs/Image or a
jpeg / png sensor_msgs/CompressedImage (:func:`colour_rgb`), depth an Image or a compressedDepth
CompressedImage (the bag reader's ``depth_metres``), which the bridge subscribes to by its
``ros2_rgb_type`` / ``ros2_depth_type`` (:data:`IMAGE_TYPES`). Colour and depth paired by stamp
within ``max_difference`` (as TUM's ``associate.py``, nearest first), K from the latest
CameraInfo, the pose interpolated at the colour stamp (a pose topic, or the tf chain
``world_frame`` -> ``camera_frame``). A pose topic's pose is of the camera's frame, or, when
``pose_frame`` (else an Odometry's ``child_frame_id``) names another, of that frame (``base_link``),
composed with tf's chain from it to ``camera_frame`` (the colour images' ``header.frame_id`` when
empty), from /tf_static and /tf fed as the tf pose type's are: T_map_cam = T_map_base @
T_base_cam, as the bag reader composes it. A frame waits until a pose at or after its stamp
arrives, and until that chain connects (past :data:`CHAIN_WAIT` frames waiting, the oldest is
refused: ``no_tf_chain``); past :data:`KEEP` frames waiting (a pose topic, a /tf edge, that
stopped), the oldest is refused: ``no_pose``.
Bad input raises :class:`Refused` naming the topic and the reason (the caller counts it): an
unknown encoding, a depth image whose size differs from the colour's, no CameraInfo in time, a
CameraInfo whose K is no camera matrix, a pose that cannot be interpolated, a tf chain from the
pose's frame to the camera's that never connects. Frames wait for the first CameraInfo as they
wait for a pose (a camera driver publishes it beside each image, and it may come after the image);
past :data:`KEEP` frames waiting with none, the oldest is refused: ``no_camera_info``.
"""

from __future__ import annotations

import struct
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fusemap.ops.geometry import GeometryError, check_intrinsics, check_pose
from fusemap.sequence.errors import SequenceError
from fusemap.sequence.rosbag import (CAMERA_INFO, COLOUR_ENCODINGS, COMPRESSED, DEPTH_ENCODINGS, IMAGE, ODOMETRY,
                                     POSE_STAMPED, PoseTrack, TfTree, _codec, _quat, _xyz, colour_rgb,
                                     depth_codec, depth_metres, frame_name)
from fusemap.types.frame import Frame

TF = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf", "/tf_static")
#: the topic a ``no_tf_chain`` refusal is labelled with: the chain's edges come on either of TF_TOPICS
TF_CHAIN = "tf"
#: what the pose topic carries, by the bridge's ``ros2_pose_type``
POSE_TYPES = {"tf": TF, "pose_stamped": POSE_STAMPED, "odometry": ODOMETRY}
#: what the colour and the depth topics carry, by the bridge's ``ros2_rgb_type`` and
#: ``ros2_depth_type``: a raw Image, or a CompressedImage (jpeg / png colour, compressedDepth
#: depth: image_transport's ``.../compressed`` and ``.../compressedDepth`` topics)
IMAGE_TYPES = {"image": IMAGE, "compressed": COMPRESSED}
#: the message types the bridge reads (the router's access control lets the bridge role
#: subscribe to topics of these types only: fusemap.runtime.access)
TYPES = (IMAGE, COMPRESSED, CAMERA_INFO, TF, POSE_STAMPED, ODOMETRY)
DEPTH_CODECS = ("png", "rvl")           # the compressedDepth codecs read (depth_metres)
GID_SIZE = 16
KEEP = 64                       # colour and depth images, pending pairs and pose samples kept
CHAIN_WAIT = 16                 # frames waiting for tf to connect the pose's frame to the camera's


class Refused(ValueError):
    """A message (or a pair) the bridge will not use: its topic and a short reason (a metric
    label) and what is wrong."""

    def __init__(self, topic: str, reason: str, problem: str):
        self.topic, self.reason, self.problem = topic, reason, problem
        super().__init__(f"{topic}: {problem}")


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs::msg::dds_::Image_`` (rmw_zenoh's type chunk)."""
    parts = ros_type.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"{ros_type!r} is not a ROS 2 type name such as sensor_msgs/msg/Image")
    package, kind, name = parts
    return f"{package}::{kind}::dds_::{name}_"


def topic_key(domain_id: int, topic: str, ros_type: str, type_hash: str = "*", key_format: str = "rmw_zenoh") -> str:
    """The key rmw_zenoh publishes ``topic`` (a fully qualified name, ``/camera/color/image_raw``)
    of ``ros_type`` on in ROS domain ``domain_id``; ``type_hash`` ``*`` matches any hash.
    ``key_format`` ``ros2dds``: zenoh-bridge-ros2dds's key instead, the topic name alone
    (``camera/color/image_raw``: no domain, type or hash; its bridge's namespace, if it has one,
    is part of the name given)."""
    name = topic.strip("/")
    if not topic.startswith("/") or not name or "//" in name or any(c in name for c in "*$?#"):
        raise ValueError(f"{topic!r} is not a fully qualified ROS 2 topic name such as /camera/color/image_raw")
    if key_format == "ros2dds":
        return name
    if key_format != "rmw_zenoh":
        raise ValueError(f"key format {key_format!r}: rmw_zenoh or ros2dds")
    if not 0 <= int(domain_id) <= 232:
        raise ValueError(f"ROS domain id {domain_id} is outside 0..232")
    return f"{int(domain_id)}/{name}/{dds_type_name(ros_type)}/{type_hash}"


def attachment(sequence: int, stamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment of a put: the sequence number and the source timestamp (ns since
    the epoch), each int64 little-endian, the GID's length (one byte) and the GID (16 bytes)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a publisher GID is {GID_SIZE} bytes, not {len(gid)}")
    return struct.pack("<qqB", int(sequence), int(stamp_ns), GID_SIZE) + bytes(gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) of an :func:`attachment`; ValueError otherwise."""
    if len(data) < 17 or len(data) != 17 + data[16]:
        raise ValueError(f"an rmw_zenoh attachment is 17 bytes and the GID, not {len(data)} bytes")
    sequence, stamp = struct.unpack_from("<qq", data)
    return sequence, stamp, bytes(data[17:])


def typestore():
    """rosbags' typestore of ROS 2 Jazzy's message definitions (the bridge's types are the same
    in Humble, Jazzy, Kilted and Rolling)."""
    from rosbags.typesys import Stores, get_typestore  # lazy: rosbags, only the bridge and bags need it

    return get_typestore(Stores.ROS2_JAZZY)


def _colour_format_read(msg) -> bool:
    """Whether a colour message's encoding (an Image) or format (a CompressedImage) is one
    :func:`colour_rgb` reads."""
    return _codec(msg) is not None if hasattr(msg, "format") else str(msg.encoding) in COLOUR_ENCODINGS


def _depth_format_read(msg) -> bool:
    """Whether a depth message's encoding (an Image) or format (a compressedDepth
    CompressedImage: its encoding and codec) is one :func:`depth_metres` reads."""
    if not hasattr(msg, "format"):
        return str(msg.encoding) in DEPTH_ENCODINGS
    encoding, codec = depth_codec(msg) or ("", "")
    return encoding in DEPTH_ENCODINGS and codec in DEPTH_CODECS


def stamp_of(msg) -> float:
    s = msg.header.stamp
    return int(s.sec) + int(s.nanosec) * 1e-9


@dataclass
class _Colour:
    stamp: float
    rgb: np.ndarray
    frame_id: str


@dataclass
class FrameAssembler:
    """Camera messages in, frames out (see the module docstring). ``pose_type``: ``tf``,
    ``pose_stamped`` or ``odometry``; ``camera_frame`` (empty: the colour images' frame id) and
    ``world_frame`` for tf (empty: the tf tree's root above the camera); ``pose_frame``: the
    frame a PoseStamped or Odometry gives the pose of (empty: an Odometry's ``child_frame_id``,
    a PoseStamped's the camera's)."""

    rgb_topic: str
    depth_topic: str
    info_topic: str
    pose_topic: str
    pose_type: str = "tf"
    camera_frame: str = ""
    world_frame: str = ""
    max_difference: float = 0.02
    pose_frame: str = ""
    K: np.ndarray | None = None
    size: tuple[int, int] | None = None                      # the CameraInfo's (width, height), if given
    colours: deque = field(default_factory=lambda: deque(maxlen=KEEP))
    depths: deque = field(default_factory=lambda: deque(maxlen=KEEP))
    pending: deque = field(default_factory=lambda: deque(maxlen=KEEP))   # paired, waiting for a pose
    poses: deque = field(default_factory=lambda: deque(maxlen=4 * KEEP))  # (stamp, t, q)
    tf: dict = field(default_factory=dict)                   # (parent, child) -> deque of (stamp, t, q)
    tf_static: dict = field(default_factory=dict)            # (parent, child) -> (t, q)
    dropped: int = 0                                         # colour images with no depth image in time
    child_frame: str = ""                                    # the first Odometry's child_frame_id
    made: list = field(default_factory=list, repr=False)     # frames made before a refusal, for the next call

    # -- feeding --------------------------------------------------------------------------------

    def colour(self, msg) -> list[Frame]:
        """A colour sensor_msgs/Image, or a jpeg / png sensor_msgs/CompressedImage (:func:`colour_rgb`)."""
        try:
            rgb = colour_rgb(msg)
        except ValueError as e:
            raise Refused(self.rgb_topic, "bad_image" if _colour_format_read(msg) else "encoding",
                          f"image {e}") from None
        self.colours.append(_Colour(stamp_of(msg), rgb, frame_name(str(msg.header.frame_id))))
        return self._pair()

    def depth(self, msg) -> list[Frame]:
        """A depth sensor_msgs/Image, or a compressedDepth sensor_msgs/CompressedImage: decoded as
        the bag reader decodes it (:func:`fusemap.sequence.rosbag.depth_metres`)."""
        try:
            depth = depth_metres(msg)
        except ValueError as e:
            raise Refused(self.depth_topic, "bad_image" if _depth_format_read(msg) else "encoding",
                          f"image {e}") from None
        self.depths.append((stamp_of(msg), depth))
        return self._pair()

    def camera_info(self, msg) -> list[Frame]:
        try:
            K = check_intrinsics(np.asarray(msg.k, dtype=np.float64).reshape(3, 3))
        except (GeometryError, ValueError, TypeError) as e:
            raise Refused(self.info_topic, "bad_camera_info", f"CameraInfo K is not a camera matrix: {e}") from None
        self.K = K
        self.size = (int(msg.width), int(msg.height)) if int(msg.width) and int(msg.height) else None
        return self._resolve()

    def pose(self, msg, topic: str | None = None) -> list[Frame]:
        """A pose message: PoseStamped, Odometry, or a TFMessage (``topic`` ``/tf_static`` for
        the static ones; on /tf or /tf_static with another pose type: the chain from the pose's
        frame to the camera's)."""
        if self.pose_type == "tf" or topic in TF_TOPICS:
            static = topic == "/tf_static"
            samples = []
            for tr in msg.transforms:
                edge = (frame_name(str(tr.header.frame_id)), frame_name(str(tr.child_frame_id)))
                samples.append((edge, stamp_of(tr), _xyz(tr.transform.translation), _quat(tr.transform.rotation)))
                self._check(topic or self.pose_topic, *samples[-1][1:], f"{edge[0]} -> {edge[1]}")
            for edge, stamp, t, q in samples:
                if static:
                    self.tf_static[edge] = (t, q)
                else:
                    self.tf.setdefault(edge, deque(maxlen=4 * KEEP)).append((stamp, t, q))
        else:
            if self.pose_type == "odometry" and not self.pose_frame:
                child = frame_name(str(msg.child_frame_id))
                self.child_frame = self.child_frame or child
                if child != self.child_frame:
                    raise Refused(self.pose_topic, "bad_pose",
                                  f"Odometry at {stamp_of(msg):.6f} is of child frame {child!r}, the first of "
                                  f"{self.child_frame!r}: name the frame with FUSEMAP_ROS2_POSE_FRAME")
            pose = msg.pose.pose if self.pose_type == "odometry" else msg.pose
            sample = (stamp_of(msg), _xyz(pose.position), _quat(pose.orientation))
            self._check(self.pose_topic, *sample, "pose")
            self.poses.append(sample)
        return self._resolve()

    @staticmethod
    def _check(topic: str, stamp: float, t, q, what: str) -> None:
        """Refuse a pose (a tf edge's) whose quaternion or translation no track takes, before it
        is kept (kept, it would refuse every frame it is interpolated for)."""
        try:
            PoseTrack([stamp], [t], [q], f"{what} at {stamp:.6f}")
        except SequenceError as e:
            raise Refused(topic, "bad_pose", e.problem) from None

    # -- pairing --------------------------------------------------------------------------------

    def _pair(self) -> list[Frame]:
        """Pair each colour image with the nearest depth image within ``max_difference``; a
        colour image older than the newest depth by more than that finds none and is dropped."""
        while self.colours and self.depths:
            c = self.colours[0]
            best = min(range(len(self.depths)), key=lambda k: abs(self.depths[k][0] - c.stamp))
            ds, depth = self.depths[best]
            if abs(ds - c.stamp) <= self.max_difference:
                self.colours.popleft()
                for _ in range(best + 1):                # depth images up to the one used are spent
                    self.depths.popleft()
                if depth.shape != c.rgb.shape[:2]:
                    raise Refused(self.depth_topic, "depth_size",
                                  f"depth image at {ds:.6f} is {depth.shape[1]}x{depth.shape[0]}, the colour "
                                  f"image it pairs with ({self.rgb_topic} at {c.stamp:.6f}) is "
                                  f"{c.rgb.shape[1]}x{c.rgb.shape[0]}; depth must be registered to colour")
                old = self.pending.popleft() if len(self.pending) == KEEP else None
                self.pending.append((c, depth))
                if old is not None and self.K is None:   # full, and no CameraInfo has come
                    raise Refused(self.info_topic, "no_camera_info",
                                  f"{KEEP} frames wait for a CameraInfo on {self.info_topic}: the oldest, "
                                  f"at {old[0].stamp:.6f}, is dropped")
                if old is not None:                      # full: the oldest waiting goes, counted
                    raise Refused(self.pose_topic, "no_pose",
                                  f"{KEEP} frames wait for a pose at or after their stamp on {self.pose_topic} "
                                  f"(or for a tf edge they need): the oldest, at {old[0].stamp:.6f}, is dropped")
            elif self.depths[-1][0] > c.stamp + self.max_difference:
                self.colours.popleft()                   # no depth will come for it
                self.dropped += 1
            else:
                break
        return self._resolve()

    def _resolve(self) -> list[Frame]:
        """The pending pairs whose pose is known, as frames (seq 0: the caller numbers them). A
        pair refused on the way is popped and its refusal raised; the frames made before it are
        kept and come out of the next call (the bridge's ``_rest`` makes it at once)."""
        out, self.made = self.made, []
        try:
            return self._resolve_into(out)
        except Refused:
            self.made = out
            raise

    def _resolve_into(self, out: list) -> list[Frame]:
        while self.pending:
            c, depth = self.pending[0]
            if self.K is None:
                break                                    # the camera's CameraInfo has not come yet
            if self.size is not None and self.size != (c.rgb.shape[1], c.rgb.shape[0]):
                self.pending.popleft()
                raise Refused(self.rgb_topic, "image_size",
                              f"image at {c.stamp:.6f} is {c.rgb.shape[1]}x{c.rgb.shape[0]}, its CameraInfo "
                              f"({self.info_topic}) says {self.size[0]}x{self.size[1]}")
            try:
                T = self._pose_at(c)
            except Refused:
                self.pending.popleft()
                raise
            if T is None:
                break                                    # the pose after it has not come yet
            self.pending.popleft()
            if T is False:
                raise Refused(self.pose_topic, "no_pose", f"no pose at or before {c.stamp:.6f}: the frame is dropped")
            out.append(Frame(seq=0, stamp=c.stamp, rgb=c.rgb, depth=depth, K=np.array(self.K), T_map_cam=T))
        return out

    def _pose_at(self, c: _Colour):
        """T_world_camera at the colour stamp; None: not yet known; False: never will be."""
        try:
            if self.pose_type == "tf":
                return self._tf_at(c)
            T = self._interpolated(self.poses, c.stamp, self.pose_topic)
            mount = self._mount(c)
            if mount is None or T is None or T is False:
                return T
            T_mount = self._chain_at(*mount, c.stamp)
            return T_mount if T_mount is None or T_mount is False else check_pose(T @ T_mount)
        except SequenceError as e:
            raise Refused(self.pose_topic, "bad_pose", e.problem) from None
        except GeometryError as e:
            raise Refused(self.pose_topic, "bad_pose", f"pose at {c.stamp:.6f}: {e}") from None

    @staticmethod
    def _track(samples, where: str) -> PoseTrack:
        s, t, q = zip(*samples)
        return PoseTrack(s, t, q, where)

    def _interpolated(self, samples, stamp: float, where: str):
        if not samples or samples[-1][0] < stamp:
            return None
        if samples[0][0] > stamp:
            return False
        T, valid = self._track(samples, where).at([stamp])
        return check_pose(T[0]) if valid[0] else False

    def _tf_tree(self, only=None) -> TfTree | None:
        """The tf edges fed (/tf_static ones constant), or those of ``only``, as a tree; None before any."""
        edges = {}
        for edge, (t, q) in self.tf_static.items():
            if only is None or edge in only:
                edges[edge] = PoseTrack([0.0], [t], [q], f"/tf_static {edge[0]} -> {edge[1]}", static=True)
        for edge, samples in self.tf.items():
            if only is None or edge in only:
                edges[edge] = self._track(samples, f"/tf {edge[0]} -> {edge[1]}")
        return TfTree(edges, "tf") if edges else None

    def _camera(self, c: _Colour) -> str:
        camera = frame_name(self.camera_frame) or c.frame_id
        if not camera:
            raise SequenceError(None, f"the images on {self.rgb_topic} carry no frame_id: set the camera frame")
        return camera

    def _tf_at(self, c: _Colour):
        """T_world_camera along tf at the colour stamp; None: not yet known (the camera or the
        world frame not yet in tf, an edge of the chain between them not yet at the stamp);
        False: never will be. Only the chain's own /tf edges are waited for."""
        tree = self._frames()
        camera = self._camera(c)
        if camera not in tree.frames():
            return None
        world = frame_name(self.world_frame) or tree.root(camera)
        if world not in tree.frames() or tree.root(world) != tree.root(camera):
            return None
        chain = self._chain_edges(tree, world, camera, c.stamp)
        if chain is None:
            return None
        T, valid = self._tf_tree(chain).chain(world, camera, [c.stamp])
        return check_pose(T[0]) if valid[0] else False

    def _frames(self) -> TfTree:
        """The frames tf has told of, as a tree (no pose read)."""
        return TfTree(dict.fromkeys([*self.tf_static, *self.tf]), "tf")

    def _chain_edges(self, tree: TfTree, a: str, b: str, stamp: float):
        """The edges between frames ``a`` and ``b`` of one tree (under their common frame); None
        while a /tf edge among them has not reached ``stamp``."""
        chain = {(tree.parent[f], f) for f in set(tree.up(a)) ^ set(tree.up(b))}
        if any(self.tf[edge][-1][0] < stamp for edge in chain if edge in self.tf):
            return None
        return chain

    def _mount(self, c: _Colour) -> tuple[str, str] | None:
        """(the pose's frame, the camera's) where they differ, else None (the pose is the camera's)."""
        frame = frame_name(self.pose_frame) or (self.child_frame if self.pose_type == "odometry" else "")
        if not frame:
            return None
        camera = self._camera(c)
        return None if frame == camera else (frame, camera)

    def _chain_at(self, frame: str, camera: str, stamp: float):
        """T_frame_camera at ``stamp`` along tf; None: not yet known (the chain not yet connected, an
        edge on it not yet at ``stamp``); False: never will be. Past :data:`CHAIN_WAIT` frames
        waiting for it to connect, the oldest is refused."""
        tree = self._frames()
        known = tree.frames()
        missing = [f for f in (frame, camera) if f not in known]
        if missing or tree.root(frame) != tree.root(camera):
            if len(self.pending) <= CHAIN_WAIT:
                return None
            why = (f"it has no frame {' or '.join(map(repr, missing))}" if missing else
                   f"{frame!r} reaches {' -> '.join(tree.up(frame))}, {camera!r} {' -> '.join(tree.up(camera))}")
            raise Refused(TF_CHAIN, "no_tf_chain",
                          f"tf (/tf_static, /tf) never connects the pose's frame {frame!r} ({self.pose_topic}) to "
                          f"the camera's {camera!r} in {len(self.pending)} frames: {why}; its frames: "
                          f"{', '.join(sorted(known)) or 'none'}. The frame at {stamp:.6f} is dropped")
        chain = self._chain_edges(tree, frame, camera, stamp)
        if chain is None:
            return None                                  # an edge of the chain not yet known at this stamp
        T, valid = self._tf_tree(chain).chain(frame, camera, [stamp])
        return T[0] if valid[0] else False

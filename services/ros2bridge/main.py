"""The ROS 2 bridge: a robot's camera topics, as rmw_zenoh publishes them, fed to a live job.

    python -m services.ros2bridge.main

It subscribes, on the zenoh router (FuseMap's, or the robot's own with
``FUSEMAP_ROS2_CONNECT``), to the colour, depth, CameraInfo and pose topics of its settings
(:class:`fusemap.runtime.settings.Ros2BridgeSettings`; colour and depth as raw Images or as
CompressedImages, by ``FUSEMAP_ROS2_RGB_TYPE`` and ``FUSEMAP_ROS2_DEPTH_TYPE``) on rmw_zenoh's keys
(:func:`fusemap.runtime.ros2.topic_key`), decodes each CDR payload with ``rosbags``, and turns
them into frames (:class:`fusemap.runtime.ros2.FrameAssembler`: colour and depth paired by
stamp, K from the CameraInfo, the pose interpolated at the colour stamp, an Odometry's
child frame or ``FUSEMAP_ROS2_POSE_FRAME`` composed with tf's chain to the camera's frame).
Each frame goes to a live job through :class:`fusemap.runtime.bridge.LiveBridge`, numbered 0, 1, ...

Its job: the one of ``FUSEMAP_ROS2_JOB`` with ``FUSEMAP_ROS2_BRIDGE_TOKEN`` (made beforehand with
``POST /jobs {"source": "live"}``), or, when they are not set, one it makes itself through the
API (``FUSEMAP_ROS2_API``, with ``FUSEMAP_API_TOKEN``) when its first frame is ready. The job gets
its end-of-stream after ``FUSEMAP_ROS2_IDLE_TIMEOUT`` seconds without a frame and when the
service is told to stop (SIGTERM, SIGINT); a bridge that makes its jobs makes a new one when
frames come again, a bridge given a job feeds that one only (later frames are dropped, counted).

Bad input is logged and counted (``fusemap_ros2_refused_total{topic,reason}`` in ``/metrics``;
every metric here is named ``fusemap_ros2_...`` there), and the bridge goes on:
a payload that is not the topic's type in CDR, an unknown image encoding, a depth image whose
size differs from the colour's, a frame before any CameraInfo, a pose that never covers a frame,
a tf chain from the pose's frame to the camera's that never connects.
/tf_static, TRANSIENT_LOCAL, is read with zenoh-ext's AdvancedSubscriber (history from the
publishers' caches, late publishers detected), so the mount published before the bridge started
is heard (docs/ros2.md).
Messages are decoded on a thread of their own; when it falls behind, the newest messages beyond
its queue are dropped (``fusemap_ros2_dropped_total{reason="queue_full"}``), as a camera driver drops.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections import Counter

from zenoh.ext import HistoryConfig, declare_advanced_subscriber

from fusemap.runtime.bridge import LiveBridge
from fusemap.runtime.bus import BusConfig, open_session, payload_bytes
from fusemap.runtime.logs import log_event
from fusemap.runtime.ros2 import IMAGE_TYPES, POSE_TYPES, TF, TF_TOPICS, FrameAssembler, Refused, topic_key, typestore
from fusemap.runtime.service import Service, run_service
from fusemap.runtime.settings import Ros2BridgeSettings, _split
from fusemap.runtime.wire import frame_message
from fusemap.sequence.rosbag import CAMERA_INFO

QUEUE = 64                       # messages waiting to be decoded
TF_STATIC = "/tf_static"         # TRANSIENT_LOCAL: read with an AdvancedSubscriber (its publishers' caches)


class Ros2BridgeService(Service):
    name = "ros2bridge"
    settings_class = Ros2BridgeSettings

    def __init__(self, settings=None, bus=None, ros_bus: BusConfig | None = None, **overrides):
        """``ros_bus``: the session configuration the ROS topics are read on (tests; default:
        ``FUSEMAP_ROS2_CONNECT``'s, or the service's own session when that is empty)."""
        super().__init__(settings, bus, **overrides)
        s = self.settings
        self.typestore = typestore()
        self.assembler = FrameAssembler(s.ros2_rgb_topic, s.ros2_depth_topic, s.ros2_info_topic, s.ros2_pose_topic,
                                        s.ros2_pose_type, s.ros2_camera_frame, s.ros2_world_frame,
                                        s.ros2_max_difference, s.ros2_pose_frame)
        self.refused: Counter = Counter()            # (topic, reason) -> messages refused
        self.jobs: list[str] = []                    # every job fed, in order
        self.bridge: LiveBridge | None = None
        self.last_frame = time.monotonic()
        self._given_used = False
        self._queue: queue.Queue = queue.Queue(QUEUE)
        if ros_bus is None and s.ros2_connect:
            ros_bus = BusConfig("client", _split(s.ros2_connect))
        self.ros_session = open_session(ros_bus) if ros_bus is not None else self.session
        self.keys = {}
        for topic, ros_type in self.topics():
            key = topic_key(s.ros2_domain_id, topic, ros_type, key_format=s.ros2_key_format)
            self.keys[topic] = key
            self.declare(self._subscribe(
                topic, key, lambda sample, topic=topic, ros_type=ros_type: self._on_sample(topic, ros_type, sample)))
        self._thread = threading.Thread(target=self._run, name="ros2bridge", daemon=True)
        self._thread.start()
        self.announce()

    def topics(self) -> list[tuple[str, str]]:
        """(topic, ROS type) of every topic read: with tf poses /tf_static too; with an Odometry or
        a PoseStamped of ``ros2_pose_frame`` (a frame not the camera's, as an Odometry's child
        frame may be) /tf_static and /tf, tf's chain from that frame to the camera's."""
        s = self.settings
        pose = [(s.ros2_pose_topic, POSE_TYPES[s.ros2_pose_type])]
        if s.ros2_pose_type == "tf":
            tf = [TF_STATIC]
        else:
            tf = list(TF_TOPICS) if s.ros2_pose_type == "odometry" or s.ros2_pose_frame else []
        pose += [(topic, TF) for topic in tf if topic != s.ros2_pose_topic]
        return [(s.ros2_rgb_topic, IMAGE_TYPES[s.ros2_rgb_type]), (s.ros2_depth_topic, IMAGE_TYPES[s.ros2_depth_type]),
                (s.ros2_info_topic, CAMERA_INFO), *pose]

    def _subscribe(self, topic: str, key: str, callback):
        """A subscriber of ``key``; for /tf_static, which a robot publishes once and TRANSIENT_LOCAL
        (robot_state_publisher, usually before the bridge starts), zenoh-ext's AdvancedSubscriber
        as rmw_zenoh declares one for a TRANSIENT_LOCAL subscription: it asks the publishers'
        caches (rmw_zenoh's AdvancedPublisher of a TRANSIENT_LOCAL topic) for what they hold, and
        those of publishers that appear later (``detect_late_publishers``: their liveliness
        tokens), so a /tf_static published before the bridge subscribed is heard too."""
        if topic != TF_STATIC:
            return self.ros_session.declare_subscriber(key, callback)
        return declare_advanced_subscriber(self.ros_session, key, callback,
                                           history=HistoryConfig(detect_late_publishers=True))

    # -- receiving ------------------------------------------------------------------------------

    def _on_sample(self, topic: str, ros_type: str, sample) -> None:
        try:
            self._queue.put_nowait((topic, ros_type, payload_bytes(sample)))
        except queue.Full:
            self.metrics.inc("ros2_dropped_total", topic=topic, reason="queue_full")

    def _run(self) -> None:
        while not self.stopped.is_set():
            try:
                item = self._queue.get(timeout=0.1)
            except queue.Empty:
                item = None
            if item is not None:
                try:
                    self._handle(*item)
                except Exception as e:            # never let one message stop the bridge
                    log_event(self.log, logging.ERROR, "message not handled", topic=item[0], error=str(e))
                    self._refuse(Refused(item[0], "internal", str(e)))
            self._check_idle()
        self._end("stopped")

    def _handle(self, topic: str, ros_type: str, payload: bytes) -> None:
        s = self.settings
        self.metrics.inc("ros2_messages_total", topic=topic)
        try:
            msg = self.typestore.deserialize_cdr(payload, ros_type)
        except Exception as e:                    # rosbags' SerdeError, struct.error, IndexError, ...
            self._refuse(Refused(topic, "cdr", f"not a {ros_type} in CDR ({type(e).__name__}: {e})"))
            return
        a = self.assembler
        try:
            if topic == s.ros2_rgb_topic:
                frames = a.colour(msg)
            elif topic == s.ros2_depth_topic:
                frames = a.depth(msg)
            elif topic == s.ros2_info_topic:
                frames = a.camera_info(msg)
            else:
                frames = a.pose(msg, topic)
        except Refused as e:
            self._refuse(e)
            frames = self._rest()
        for frame in frames:
            self._send(frame)

    def _rest(self) -> list:
        """The frames the pairs behind a refused one make (each refused one counted)."""
        while True:
            try:
                return self.assembler._resolve()
            except Refused as e:
                self._refuse(e)

    def _refuse(self, error: Refused) -> None:
        self.refused[(error.topic, error.reason)] += 1
        self.metrics.inc("ros2_refused_total", topic=error.topic, reason=error.reason)
        log_event(self.log, logging.WARNING, "message refused", topic=error.topic, reason=error.reason,
                  error=error.problem)

    # -- the job --------------------------------------------------------------------------------

    def _send(self, frame) -> None:
        if self.bridge is None and not self._open_job():
            self.metrics.inc("ros2_dropped_total", topic=self.settings.ros2_rgb_topic, reason="no_job")
            return
        frame = dataclasses.replace(frame, seq=self.bridge.frames)
        self.bridge.send(frame_message(self.bridge.job, frame))
        self.last_frame = time.monotonic()
        self.metrics.inc("ros2_frames_sent_total")

    def _open_job(self) -> bool:
        s = self.settings
        if s.ros2_job:
            if self._given_used:
                return False                       # its end-of-stream is sent: it takes no more frames
            self._given_used = True
            job, token = s.ros2_job, s.ros2_bridge_token
        else:
            from fusemap.client import Client, ClientError  # lazy: httpx, only when the bridge makes jobs

            try:
                with Client(s.ros2_api, token=s.api_token, timeout=30.0) as api:
                    created = api.create_job("live", s.ros2_mode or None)
            except ClientError as e:
                log_event(self.log, logging.ERROR, "could not make a live job", api=s.ros2_api, error=str(e))
                self.metrics.inc("ros2_job_errors_total")
                return False
            job, token = created.id, created.bridge_token or ""
        self.bridge = LiveBridge(self.session, job, token)
        self.jobs.append(job)
        self.metrics.inc("ros2_jobs_total")
        log_event(self.log, logging.INFO, "feeding a live job", job=job)
        return True

    def _check_idle(self) -> None:
        idle = self.settings.ros2_idle_timeout
        if self.bridge is not None and idle > 0 and time.monotonic() - self.last_frame > idle:
            self._end("idle")

    def _end(self, why: str) -> None:
        if self.bridge is None:
            return
        bridge, self.bridge = self.bridge, None
        try:
            bridge.end()
            log_event(self.log, logging.INFO, "end-of-stream sent", job=bridge.job, frames=bridge.frames, why=why)
        except Exception as e:                     # the session may be closing
            log_event(self.log, logging.ERROR, "could not send the end-of-stream", job=bridge.job, error=str(e))

    def update_metrics(self) -> None:
        self.metrics.set("ros2_queue_depth", self._queue.qsize())
        self.metrics.set("ros2_unpaired_total", self.assembler.dropped)

    def close(self) -> None:
        """Stop: the job's end-of-stream is sent (the decoding thread's last act), then the
        sessions close."""
        self.stopped.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=30)
        super().close()
        if self.ros_session is not self.session and not self.ros_session.is_closed():
            self.ros_session.close()


def main() -> None:
    run_service(Ros2BridgeService)


if __name__ == "__main__":
    main()

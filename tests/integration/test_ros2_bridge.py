"""The ROS 2 bridge (services/ros2bridge), for real on one router: a "robot" publishes CDR
messages serialised by rosbags (rgb8 colour, 16UC1 depth, CameraInfo, PoseStamped or tf) on
rmw_zenoh's keys, with rmw_zenoh's attachment; the real bridge makes a live job through the
real API, the real coordinator, source, fusion, mapper and 3D worker map it, and the job
completes with every frame in its map after the bridge's idle end-of-stream. Bad messages (an
unknown encoding, a depth size unlike the colour's, no CameraInfo yet, a payload that is no
CDR of its type) are refused one by one and counted, and the bridge goes on."""

from __future__ import annotations

import os
from contextlib import ExitStack

import numpy as np
import pytest

pytest.importorskip("rosbags")

from fusemap.client import Client  # noqa: E402
from fusemap.runtime.bus import open_session, wait_for  # noqa: E402
from fusemap.runtime.ros2 import TF, attachment, topic_key, typestore  # noqa: E402
from fusemap.sim.world import World  # noqa: E402
from fusemap.types.units import depth_to_units  # noqa: E402
from proto import FrameMessage, keys  # noqa: E402
from services.api.app import create_app  # noqa: E402
from services.ros2bridge.main import Ros2BridgeService  # noqa: E402
from tests.conftest import serving  # noqa: E402
from tests.ros_messages import CAMERA_INFO, IMAGE, ODOMETRY, POSE_STAMPED, Messages  # noqa: E402
from tests.services import start_services  # noqa: E402

RGB, DEPTH, INFO, POSE = ("/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw",
                          "/camera/color/camera_info", "/camera/pose")
EPOCH = 1718000000.0
TS = typestore()
M = Messages(TS)


class Robot:
    """A ROS 2 robot as rmw_zenoh puts its topics on zenoh: CDR payloads on
    ``<domain>/<topic>/<DDS type>/<RIHS01 hash>`` with the attachment of each put."""

    def __init__(self, session, domain: int = 0, key_format: str = "rmw_zenoh"):
        self.session, self.domain, self.sequence, self.key_format = session, domain, 0, key_format
        self.publishers = {}
        self.gid = os.urandom(16)

    def publisher(self, topic: str, msgtype: str):
        if topic not in self.publishers:
            key = topic_key(self.domain, topic, msgtype, TS.hash_rihs01(msgtype), self.key_format)
            self.publishers[topic] = self.session.declare_publisher(key)
        return self.publishers[topic]

    def wait_matched(self, timeout: float = 20.0) -> None:
        """Until the bridge's subscriber of every topic published on is known to the router."""
        assert wait_for(lambda: all(p.matching_status.matching for p in self.publishers.values()), timeout)

    def put(self, topic: str, msgtype: str, msg=None, raw: bytes | None = None) -> None:
        self.sequence += 1
        payload = raw if raw is not None else bytes(TS.serialize_cdr(msg, msgtype))
        self.publisher(topic, msgtype).put(payload, attachment=attachment(self.sequence, 0, self.gid))

    def image(self, topic: str, stamp: float, pixels: np.ndarray, encoding: str) -> None:
        self.put(topic, IMAGE, M.image(stamp, "camera_color_optical_frame", pixels, encoding))

    def camera_info(self, stamp: float, K, width: int, height: int) -> None:
        self.put(INFO, CAMERA_INFO, M.camera_info(stamp, "camera_color_optical_frame", K, width, height))

    def pose(self, stamp: float, T) -> None:
        self.put(POSE, POSE_STAMPED, M.pose_stamped(stamp, "map", T))

    def odometry(self, stamp: float, T) -> None:
        self.put("/odom", ODOMETRY, M.odometry(stamp, "map", "camera", T))

    def tf(self, stamp: float, parent: str, child: str, T, static: bool = False) -> None:
        self.put("/tf_static" if static else "/tf", TF, M.tf(stamp, [(parent, child, T)]))

    def frame(self, f, stamp: float, pose: str = "pose_stamped") -> None:
        """One camera frame as a RealSense-like driver publishes it: the pose around it, colour
        rgb8, depth 16UC1 (mm) 3 ms earlier."""
        h, w = f.depth.shape
        self.camera_info(stamp, f.K, w, h)
        if pose == "tf":
            self.tf(stamp - 0.001, "map", "camera_color_optical_frame", f.T_map_cam)
            self.tf(stamp + 0.001, "map", "camera_color_optical_frame", f.T_map_cam)
        elif pose == "odometry":
            self.odometry(stamp - 0.001, f.T_map_cam)
            self.odometry(stamp + 0.001, f.T_map_cam)
        else:
            self.pose(stamp - 0.001, f.T_map_cam)
            self.pose(stamp + 0.001, f.T_map_cam)
        self.image(RGB, stamp, f.rgb, "rgb8")
        self.image(DEPTH, stamp - 0.003, depth_to_units(f.depth, 1000.0), "16UC1")


def declare_all(robot: Robot, pose: str = "pose_stamped") -> None:
    robot.publisher(INFO, "sensor_msgs/msg/CameraInfo")
    robot.publisher(RGB, "sensor_msgs/msg/Image")
    robot.publisher(DEPTH, "sensor_msgs/msg/Image")
    if pose == "tf":
        robot.publisher("/tf", TF)
    elif pose == "odometry":
        robot.publisher("/odom", "nav_msgs/msg/Odometry")
    else:
        robot.publisher(POSE, "geometry_msgs/msg/PoseStamped")


@pytest.mark.parametrize("pose", ["pose_stamped", "tf"])
def test_a_live_job_fed_by_the_ros2_bridge_completes_with_every_frame(bus_config, tmp_path, pose):
    frames = list(World.build("miniroom:1", 0, "day").frames(8, 64, 48))
    with ExitStack() as stack:
        def keep(service):
            stack.callback(service.close)
            return service

        services = start_services(stack, bus_config, tmp_path, fusions=("f1",), mappers=("m1",), shared_state=False,
                                  job_stall_timeout=10.0)
        mapper, data = services.mappers["m1"], services.data
        url = stack.enter_context(serving(create_app(bus=bus_config, data_root=data)))
        bridge = keep(Ros2BridgeService(bus=bus_config, instance="b1", ros2_api=url, ros2_mode="3d",
                                        ros2_idle_timeout=5.0, ros2_pose_type=pose,
                                        ros2_pose_topic="/tf" if pose == "tf" else POSE))
        robot_session = open_session(bus_config)
        stack.callback(robot_session.close)
        robot = Robot(robot_session)
        declare_all(robot, pose)
        robot.wait_matched()
        for i, f in enumerate(frames):
            robot.frame(f, EPOCH + 0.1 * i, pose)
        # the last frame waits for a pose after its stamp: one more pose closes it
        if pose == "tf":
            robot.tf(EPOCH + 1.0, "map", "camera_color_optical_frame", frames[-1].T_map_cam)
        else:
            robot.pose(EPOCH + 1.0, frames[-1].T_map_cam)
        assert wait_for(lambda: len(bridge.jobs) == 1, 60), bridge.refused
        job = bridge.jobs[0]
        with Client(url) as api:
            done = api.wait_for_job(job, timeout=120)
        assert done.state.value == "completed", done
        assert not bridge.refused and bridge.jobs == [job]     # one job: no idle end split the stream
        assert np.array_equal(sorted(mapper.maps[job].seqs), np.arange(len(frames)))


def test_bad_messages_are_refused_and_counted_and_the_bridge_goes_on(bus_config):
    f = next(iter(World.build("miniroom:1", 0, "day").frames(1, 64, 48)))
    h, w = f.depth.shape
    mm = depth_to_units(f.depth, 1000.0)
    with ExitStack() as stack:
        bridge = Ros2BridgeService(bus=bus_config, instance="b1", ros2_job="job1", ros2_bridge_token="t" * 32,
                                   ros2_pose_type="pose_stamped", ros2_pose_topic=POSE, ros2_idle_timeout=0)
        stack.callback(bridge.close)
        session = open_session(bus_config)
        stack.callback(session.close)
        sent = []
        stack.callback(session.declare_subscriber(
            keys.frames("job1"), lambda s: sent.append(FrameMessage.decode(s.payload.to_bytes()))).undeclare)
        robot = Robot(session)
        declare_all(robot)
        robot.wait_matched()

        def refused(topic, reason, n=1):
            assert wait_for(lambda: bridge.refused[(topic, reason)] == n, 20), bridge.refused

        robot.pose(EPOCH - 1.0, f.T_map_cam)
        # a colour and a depth pair before any CameraInfo
        robot.image(RGB, EPOCH, f.rgb, "rgb8")
        robot.image(DEPTH, EPOCH, mm, "16UC1")
        refused(INFO, "no_camera_info")
        robot.camera_info(EPOCH, f.K, w, h)
        # an encoding the bridge does not read, on each image topic
        robot.image(RGB, EPOCH + 0.1, f.rgb[:, :, :2].copy(), "yuv422")
        refused(RGB, "encoding")
        robot.image(DEPTH, EPOCH + 0.1, mm.astype(np.float64), "64FC1")
        refused(DEPTH, "encoding")
        # a depth image of another size than the colour's
        robot.image(RGB, EPOCH + 0.2, f.rgb, "rgb8")
        robot.image(DEPTH, EPOCH + 0.2, mm[: h // 2].copy(), "16UC1")
        refused(DEPTH, "depth_size")
        # bytes that are no CameraInfo in CDR
        robot.put(INFO, "sensor_msgs/msg/CameraInfo", raw=b"\x00\x01\x00\x00" + b"\xff" * 7)
        refused(INFO, "cdr")
        # and a good frame still makes it through
        robot.frame(f, EPOCH + 0.3)
        robot.pose(EPOCH + 1.0, f.T_map_cam)
        assert wait_for(lambda: len(sent) == 1, 20), bridge.refused
        assert sent[0].seq == 0 and sent[0].token == "t" * 32 and sent[0].rgb.shape == (h, w, 3)
        assert np.array_equal(sent[0].depth, mm) and np.allclose(sent[0].T_map_cam, f.T_map_cam, atol=1e-6)
        assert sum(bridge.refused.values()) == 5, bridge.refused


def test_a_dds_robot_behind_zenoh_bridge_ros2dds_is_read_on_its_keys(bus_config):
    """FUSEMAP_ROS2_KEY_FORMAT=ros2dds: the topic name alone as the key (zenoh-bridge-ros2dds), the
    same CDR payloads; the frame goes out as from rmw_zenoh's keys."""
    f = next(iter(World.build("miniroom:1", 0, "day").frames(1, 64, 48)))
    with ExitStack() as stack:
        bridge = Ros2BridgeService(bus=bus_config, instance="b1", ros2_job="job1", ros2_bridge_token="t" * 32,
                                   ros2_key_format="ros2dds", ros2_pose_type="odometry", ros2_pose_topic="/odom",
                                   ros2_idle_timeout=0)
        stack.callback(bridge.close)
        assert bridge.keys == {RGB: RGB[1:], DEPTH: DEPTH[1:], INFO: INFO[1:], "/odom": "odom"}
        session = open_session(bus_config)
        stack.callback(session.close)
        sent = []
        stack.callback(session.declare_subscriber(
            keys.frames("job1"), lambda s: sent.append(FrameMessage.decode(s.payload.to_bytes()))).undeclare)
        robot = Robot(session, key_format="ros2dds")
        declare_all(robot, "odometry")
        robot.wait_matched()
        robot.frame(f, EPOCH, "odometry")
        robot.odometry(EPOCH + 1.0, f.T_map_cam)
        assert wait_for(lambda: len(sent) == 1, 20), bridge.refused
        assert np.allclose(sent[0].T_map_cam, f.T_map_cam, atol=1e-6) and not bridge.refused

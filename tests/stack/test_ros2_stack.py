"""The ROS 2 bridge through ``fusemap up`` (the real command line, a subprocess), as docs/ros2.md
tells a user to map a live robot: ``FUSEMAP_ROS2_*`` in the environment and ``--scale
ros2bridge=1``. The test is the robot: its own zenoh router (``rmw_zenohd``: no FuseMap
credentials, as docs/ros2.md "Which router the bridge subscribes on" connects a robot, through
``FUSEMAP_ROS2_CONNECT``) and a node on it that publishes the committed TUM RGB-D sample
(tests/data/tum_freiburg1_rpy: real colour, depth, camera and ground-truth poses) on rmw_zenoh's
keys as rosbags-serialised CDR: rgb8 Image, 16UC1 Image, CameraInfo and nav_msgs Odometry, with
rmw_zenoh's attachment. The bridge, logged in to the stack's router as ``bridge``, makes a live
job through the API, feeds it every frame and ends it when the robot goes quiet; the REST API
shows that job completed with every frame integrated and a map that holds them and objects.

(The robot's message builders are this file's own: tests/ros_messages.py, where the ROS 2
bridge's tests are to share them, did not exist yet.)"""

from __future__ import annotations

import os
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml

pytest.importorskip("rosbags")

from scipy.spatial.transform import Rotation  # noqa: E402

from fusemap.runtime.bus import BusConfig, open_router, open_session, wait_for  # noqa: E402
from fusemap.runtime.ros2 import attachment, topic_key, typestore  # noqa: E402
from fusemap.runtime.settings import Ros2BridgeSettings, env_name  # noqa: E402
from fusemap.sequence.tum import TumSequence  # noqa: E402
from fusemap.types.units import depth_to_units  # noqa: E402
from tests.conftest import JOB_ENDED, free_port  # noqa: E402
from tests.stack.test_stack import COMPOSE_FILE, fusemap  # noqa: E402
from tests.waiting import wait_until  # noqa: E402

TUM_SAMPLE = Path(__file__).resolve().parents[1] / "data" / "tum_freiburg1_rpy"
RGB, DEPTH, INFO, ODOM = ("/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw",
                          "/camera/color/camera_info", "/odom")
OPTICAL = "camera_color_optical_frame"
TS = typestore()


class Robot:
    """A ROS 2 node on rmw_zenoh: CDR payloads on ``<domain>/<topic>/<DDS type>/<RIHS01 hash>``,
    each put with rmw_zenoh's attachment (the realsense topics, odometry of the camera)."""

    def __init__(self, session):
        self.session, self.sequence, self.gid, self.publishers = session, 0, os.urandom(16), {}
        for topic, msgtype in ((INFO, "sensor_msgs/msg/CameraInfo"), (RGB, "sensor_msgs/msg/Image"),
                               (DEPTH, "sensor_msgs/msg/Image"), (ODOM, "nav_msgs/msg/Odometry")):
            key = topic_key(0, topic, msgtype, TS.hash_rihs01(msgtype))
            self.publishers[topic] = (session.declare_publisher(key), msgtype)

    def matched(self) -> bool:
        """Whether a subscriber of every topic (the bridge's) is known to the robot's router."""
        return all(p.matching_status.matching for p, _ in self.publishers.values())

    def put(self, topic: str, msg) -> None:
        publisher, msgtype = self.publishers[topic]
        self.sequence += 1
        publisher.put(bytes(TS.serialize_cdr(msg, msgtype)), attachment=attachment(self.sequence, 0, self.gid))

    def header(self, stamp: float, frame_id: str):
        sec = int(np.floor(stamp))
        return TS.types["std_msgs/msg/Header"](stamp=TS.types["builtin_interfaces/msg/Time"](
            sec=sec, nanosec=int(round((stamp - sec) * 1e9))), frame_id=frame_id)

    def image(self, topic: str, stamp: float, pixels: np.ndarray, encoding: str) -> None:
        pixels = np.ascontiguousarray(pixels)
        h, w = pixels.shape[:2]
        self.put(topic, TS.types["sensor_msgs/msg/Image"](
            header=self.header(stamp, OPTICAL), height=h, width=w, encoding=encoding, is_bigendian=0,
            step=pixels.nbytes // h, data=pixels.view(np.uint8).reshape(-1)))

    def camera_info(self, stamp: float, K, width: int, height: int) -> None:
        t, K = TS.types, np.asarray(K, np.float64)
        self.put(INFO, t["sensor_msgs/msg/CameraInfo"](
            header=self.header(stamp, OPTICAL), height=height, width=width, distortion_model="plumb_bob",
            d=np.zeros(5), k=K.reshape(-1), r=np.eye(3).reshape(-1), p=np.hstack([K, np.zeros((3, 1))]).reshape(-1),
            binning_x=0, binning_y=0,
            roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)))

    def odometry(self, stamp: float, T) -> None:
        t = TS.types
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                                           orientation=t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
        zero = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        self.put(ODOM, t["nav_msgs/msg/Odometry"](
            header=self.header(stamp, "map"), child_frame_id=OPTICAL,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36))))

    def frame(self, f) -> None:
        """One camera frame as a RealSense driver publishes it: CameraInfo, odometry around the
        frame, colour rgb8 and its aligned depth 16UC1 (mm) 3 ms earlier."""
        h, w = f.depth.shape
        self.camera_info(f.stamp, f.K, w, h)
        self.odometry(f.stamp - 0.001, f.T_map_cam)
        self.odometry(f.stamp + 0.001, f.T_map_cam)
        self.image(RGB, f.stamp, f.rgb, "rgb8")
        self.image(DEPTH, f.stamp - 0.003, depth_to_units(f.depth, 1000.0), "16UC1")


def test_the_compose_bridge_takes_every_setting_of_the_robot_from_the_shell():
    """docker compose passes a container only the variables its service names: the ros2bridge
    service names each of the bridge's settings but its API (the compose file's own) with no
    value, so that `X=... docker compose up` gives it as `X=... fusemap up` does."""
    env = yaml.safe_load(COMPOSE_FILE.read_text())["services"]["ros2bridge"]["environment"]
    settings = {env_name(Ros2BridgeSettings, f) for f in Ros2BridgeSettings.model_fields
                if f.startswith("ros2_") or f == "api_token"}
    assert {k for k, v in env.items() if v is None} == settings - {"FUSEMAP_ROS2_API"}
    assert env["FUSEMAP_ROS2_API"] == "http://api:8000"


@pytest.mark.slow
def test_a_live_job_fed_by_the_ros2_bridge_through_fusemap_up_completes_with_every_frame(tmp_path):
    frames = list(TumSequence(TUM_SAMPLE))
    robot_router = f"tcp/127.0.0.1:{free_port()}"      # the robot's rmw_zenohd
    root, here = tmp_path / "stack", tmp_path / "here"
    here.mkdir()
    router, api_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    url = f"http://127.0.0.1:{api_port}"
    rmw_zenohd = open_router([robot_router])
    try:
        node = open_session(BusConfig("client", [robot_router]))      # a node of the robot, on its router
        try:
            robot = Robot(node)
            # what docs/ros2.md "With fusemap up" runs, on this test's folders and free ports
            up = fusemap("up", "--file", str(COMPOSE_FILE), "--dir", str(root), "--router", router,
                         "--api-port", str(api_port), "--scale", "ros2bridge=1", timeout=240, cwd=here,
                         FUSEMAP_ROS2_CONNECT=robot_router, FUSEMAP_ROS2_POSE_TYPE="odometry",
                         FUSEMAP_ROS2_POSE_TOPIC=ODOM, FUSEMAP_ROS2_IDLE_TIMEOUT="5")
            try:
                assert up.returncode == 0 and "FuseMap is up" in up.stdout, (up.stdout, up.stderr)
                assert wait_for(robot.matched, 60), "the bridge did not subscribe on the robot's router"
                for f in frames:
                    robot.frame(f)
                robot.odometry(frames[-1].stamp + 0.5, frames[-1].T_map_cam)   # a pose after the last frame
                with httpx.Client(base_url=url, timeout=60) as api:
                    def live_jobs():
                        jobs = [j for j in api.get("/jobs").json()["jobs"] if j["source"] == "live"]
                        return jobs if jobs else None

                    (job,) = wait_until(live_jobs, 120, what="the bridge's live job")
                    last = {}

                    def ended():
                        last["job"] = api.get(f"/jobs/{job['id']}").json()
                        return last["job"] if last["job"]["state"] in JOB_ENDED else None

                    state = wait_until(ended, 300, interval=0.3, what=lambda: f"the live job ended ({last})")
                    n = len(frames)
                    assert state["state"] == "completed" and state["error"] is None, state
                    assert {k: state["frames"][k] for k in ("sent", "fused", "integrated", "failed", "resent")} == \
                        {"sent": n, "fused": n, "integrated": n, "failed": 0, "resent": 0}, state
                    m = api.get(f"/jobs/{job['id']}/map").json()
                    assert m["complete"] and m["frames"] == n, m
                    objects = api.get(f"/jobs/{job['id']}/map/objects").json()["objects"]
                    assert objects, m
                    assert [j["id"] for j in api.get("/jobs").json()["jobs"] if j["source"] == "live"] == [job["id"]]
            finally:
                down = fusemap("down", "--dir", str(root))
                assert down.returncode == 0, (down.stdout, down.stderr)
        finally:
            node.close()
    finally:
        rmw_zenohd.close()

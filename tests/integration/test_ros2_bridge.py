"""The ROS 2 bridge (services/ros2bridge), for real on one router: a "robot" (tests/ros_robot.py,
RELIABLE + KEEP_ALL publishers: congestion control BLOCK) publishes CDR messages serialised by
rosbags (rgb8 colour, 16UC1 depth, CameraInfo, PoseStamped or tf; or jpeg / png CompressedImage
colour and compressedDepth depth) on rmw_zenoh's keys, with rmw_zenoh's attachment; the real
bridge makes a live job through the real API, the real coordinator, source, fusion, mapper and 3D
worker map it, and the job completes with every frame in its map (and its frame total) after the
bridge's idle end-of-stream. Compressed topics give the frames plain Images give. A frame before
the first CameraInfo waits for it. Bad messages (an unknown encoding, a depth size unlike the
colour's, a payload that is no CDR of its type) are refused one by one and counted, and the bridge
goes on. An Odometry of the
robot's base_link, with /tf_static's chain from it to the camera's optical frame, gives the
camera's poses, /tf_static published (TRANSIENT_LOCAL, an AdvancedPublisher's cache) before the
bridge started or after."""

from __future__ import annotations

import json
from contextlib import ExitStack

import numpy as np
import pytest

pytest.importorskip("rosbags")

import zenoh  # noqa: E402
from fusemap.client import Client  # noqa: E402
from fusemap.runtime import access  # noqa: E402
from fusemap.runtime.bus import BusConfig, open_router, open_session, wait_for  # noqa: E402
from fusemap.sim.world import World  # noqa: E402
from fusemap.types.units import depth_to_units  # noqa: E402
from proto import FrameMessage, keys  # noqa: E402
from services.api.app import create_app  # noqa: E402
from services.ros2bridge.main import Ros2BridgeService  # noqa: E402
from tests.conftest import free_port, serving  # noqa: E402
from tests.ros_robot import BASE, DEPTH, INFO, MOUNT, POSE, RGB, Robot, robot_session  # noqa: E402
from tests.services import start_services  # noqa: E402

EPOCH = 1718000000.0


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
        robot_session = open_session(bus_config)
        stack.callback(robot_session.close)
        robot = Robot(robot_session, pose)
        bridge = keep(Ros2BridgeService(bus=bus_config, instance="b1", ros2_api=url, ros2_mode="3d",
                                        ros2_idle_timeout=5.0, **robot.bridge_settings()))
        robot.wait_matched()
        for i, f in enumerate(frames):
            robot.frame(f, EPOCH + 0.1 * i)
        robot.pose(EPOCH + 1.0, frames[-1].T_map_cam)   # the last frame waits for a pose after its stamp
        assert wait_for(lambda: len(bridge.jobs) == 1, 60), bridge.refused
        job = bridge.jobs[0]
        with Client(url) as api:
            done = api.wait_for_job(job, timeout=120)
        assert done.state.value == "completed", done
        # every frame made it (BLOCK: none dropped on the way), and the end-of-stream's count is the total
        assert bridge.metrics.get("ros2_frames_sent_total") == len(frames)
        assert (done.frames.total, done.frames.sent, done.frames.integrated) == (len(frames),) * 3, done.frames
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
        robot.wait_matched()

        def refused(topic, reason, n=1):
            assert wait_for(lambda: bridge.refused[(topic, reason)] == n, 20), bridge.refused

        robot.pose(EPOCH - 1.0, f.T_map_cam)
        # a colour and a depth pair before any CameraInfo: it waits for one (and goes out below)
        robot.image(RGB, EPOCH, f.rgb, "rgb8")
        robot.image(DEPTH, EPOCH, mm, "16UC1")
        assert wait_for(lambda: len(bridge.assembler.pending) == 1, 20), bridge.refused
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
        robot.put(INFO, raw=b"\x00\x01\x00\x00" + b"\xff" * 7)
        refused(INFO, "cdr")
        # and a good frame still makes it through
        robot.frame(f, EPOCH + 0.3)
        robot.pose(EPOCH + 1.0, f.T_map_cam)
        assert wait_for(lambda: len(sent) == 2, 20), bridge.refused
        assert [m.seq for m in sent] == [0, 1] and [m.stamp for m in sent] == pytest.approx([EPOCH, EPOCH + 0.3])
        for m in sent:
            assert m.token == "t" * 32 and m.rgb.shape == (h, w, 3) and np.array_equal(m.depth, mm)
            assert np.allclose(m.T_map_cam, f.T_map_cam, atol=1e-6)
        assert sum(bridge.refused.values()) == 4, bridge.refused


@pytest.mark.parametrize("colour,depth", [("rgb8", "16UC1"), ("png", "16UC1 png"), ("jpeg", "16UC1 rvl"),
                                           ("png", "32FC1 png")])
def test_compressed_colour_and_depth_topics_give_the_frames_plain_images_give(bus_config, colour, depth):
    """A robot on a wireless link sends image_transport's compressed topics: jpeg / png colour on
    ``.../compressed``, compressedDepth (PNG or RVL; 16UC1 millimetres or 32FC1's quantised
    inverse depth) on ``.../compressedDepth``, as sensor_msgs/CompressedImage; with
    FUSEMAP_ROS2_RGB_TYPE / FUSEMAP_ROS2_DEPTH_TYPE=compressed the bridge subscribes to those keys
    (the CompressedImage type chunk) and sends the frames the plain Images make (rgb8, 16UC1: the
    first case): png and 16UC1 exactly, jpeg within its loss, 32FC1 within its quantisation."""
    frames = list(World.build("miniroom:1", 0, "day").frames(2, 64, 48))
    with ExitStack() as stack:
        session = open_session(bus_config)
        stack.callback(session.close)
        robot = Robot(session, "pose_stamped", colour=colour, depth=depth)
        settings = robot.bridge_settings()
        bridge = Ros2BridgeService(bus=bus_config, instance="b1", ros2_job="job1", ros2_bridge_token="t" * 32,
                                   ros2_idle_timeout=0, **settings)
        stack.callback(bridge.close)
        for topic, kind in ((robot.rgb_topic, settings["ros2_rgb_type"]), (robot.depth_topic, settings["ros2_depth_type"])):
            assert bridge.keys[topic] == f"0/{topic[1:]}/sensor_msgs::msg::dds_::" + \
                ("CompressedImage_/*" if kind == "compressed" else "Image_/*")
        sent = []
        stack.callback(session.declare_subscriber(
            keys.frames("job1"), lambda s: sent.append(FrameMessage.decode(s.payload.to_bytes()))).undeclare)
        robot.wait_matched()
        for i, f in enumerate(frames):
            robot.frame(f, EPOCH + 0.1 * i)
        robot.pose(EPOCH + 1.0, frames[-1].T_map_cam)
        assert wait_for(lambda: len(sent) == len(frames), 30), (bridge.refused, sent)
        assert not bridge.refused and bridge.assembler.dropped == 0
        for i, (got, f) in enumerate(zip(sent, frames)):
            mm = depth_to_units(f.depth, 1000.0)
            assert got.seq == i and got.stamp == pytest.approx(EPOCH + 0.1 * i, abs=1e-6)
            assert np.allclose(got.K, f.K) and np.allclose(got.T_map_cam, f.T_map_cam, atol=1e-6)
            if colour == "jpeg":
                assert got.rgb.shape == f.rgb.shape and np.abs(got.rgb.astype(int) - f.rgb).mean() < 4
            else:
                assert np.array_equal(got.rgb, f.rgb)
            if depth.startswith("32FC1"):            # A / (v - B), v truncated: within 2 mm below 4 m
                assert np.array_equal(got.depth > 0, mm > 0)
                assert np.abs(got.depth.astype(int) - mm).max() <= 2 and mm.max() < 4000
            else:
                assert np.array_equal(got.depth, mm)


def test_a_dds_robot_behind_zenoh_bridge_ros2dds_is_read_on_its_keys(bus_config):
    """FUSEMAP_ROS2_KEY_FORMAT=ros2dds: the topic name alone as the key (zenoh-bridge-ros2dds), the
    same CDR payloads; the frame goes out as from rmw_zenoh's keys."""
    f = next(iter(World.build("miniroom:1", 0, "day").frames(1, 64, 48)))
    with ExitStack() as stack:
        bridge = Ros2BridgeService(bus=bus_config, instance="b1", ros2_job="job1", ros2_bridge_token="t" * 32,
                                   ros2_key_format="ros2dds", ros2_pose_type="odometry", ros2_pose_topic="/odom",
                                   ros2_idle_timeout=0)
        stack.callback(bridge.close)
        assert bridge.keys == {RGB: RGB[1:], DEPTH: DEPTH[1:], INFO: INFO[1:], "/odom": "odom", "/tf": "tf",
                               "/tf_static": "tf_static"}   # an Odometry's child frame may need tf
        session = open_session(bus_config)
        stack.callback(session.close)
        sent = []
        stack.callback(session.declare_subscriber(
            keys.frames("job1"), lambda s: sent.append(FrameMessage.decode(s.payload.to_bytes()))).undeclare)
        robot = Robot(session, "odometry", key_format="ros2dds")
        robot.wait_matched()
        robot.frame(f, EPOCH)
        robot.pose(EPOCH + 1.0, f.T_map_cam)
        assert wait_for(lambda: len(sent) == 1, 20), bridge.refused
        assert np.allclose(sent[0].T_map_cam, f.T_map_cam, atol=1e-6) and not bridge.refused


@pytest.mark.parametrize("mounted_first", [False, True], ids=["mounted_later", "mounted_before_the_bridge"])
def test_an_odometry_of_the_base_is_composed_with_tf_static_to_the_camera(bus_config, mounted_first):
    """A real robot's /odom gives base_link in odom, and /tf_static the camera's optical frame on
    base_link: the bridge subscribes to both, a frame waits until the chain has come, and each
    frame goes out with the camera's pose (T_map_base @ T_base_cam). /tf_static is TRANSIENT_LOCAL,
    published once, usually before the bridge starts (robot_state_publisher): the robot publishes
    it as rmw_zenoh does (an AdvancedPublisher with a cache), and the bridge, which reads it with
    an AdvancedSubscriber, gets the mount from the cache when it was put before the bridge existed
    (``mounted_before_the_bridge``) as well as live (``mounted_later``)."""
    frames = list(World.build("miniroom:1", 0, "day").frames(3, 64, 48))
    with ExitStack() as stack:
        session = robot_session(bus_config)
        stack.callback(session.close)
        robot = Robot(session, "odometry", base=True)
        if mounted_first:
            robot.mount()                               # once, before any subscriber of it exists
        bridge = Ros2BridgeService(bus=bus_config, instance="b1", ros2_job="job1", ros2_bridge_token="t" * 32,
                                   ros2_idle_timeout=0, **robot.bridge_settings())
        stack.callback(bridge.close)
        assert bridge.keys["/tf_static"] == "0/tf_static/tf2_msgs::msg::dds_::TFMessage_/*"
        sent = []
        stack.callback(session.declare_subscriber(
            keys.frames("job1"), lambda s: sent.append(FrameMessage.decode(s.payload.to_bytes()))).undeclare)
        robot.wait_matched()
        a = bridge.assembler
        # first the bridge holds a CameraInfo (a put right after the subscriber matched can reach
        # no one, and the frames would wait for one)
        h, w = frames[0].depth.shape

        def bridge_holds_camera_info() -> bool:
            robot.camera_info(EPOCH - 0.5, frames[0].K, w, h)
            return wait_for(lambda: a.K is not None, 0.2)

        assert wait_for(bridge_holds_camera_info, 20), bridge.refused
        if mounted_first:
            assert wait_for(lambda: len(a.tf_static) == len(MOUNT), 20), bridge.refused   # from the robot's cache
        else:
            robot.frame(frames[0], EPOCH)               # before the chain: it waits
            assert wait_for(lambda: len(a.pending) == 1 and len(a.poses) == 2, 20), bridge.refused  # images and poses came
            assert sent == [] and a.child_frame == BASE
            robot.mount()
            assert wait_for(lambda: len(sent) == 1, 20), bridge.refused
        for i, f in enumerate(frames[1:] if not mounted_first else frames, 0 if mounted_first else 1):
            robot.frame(f, EPOCH + 0.1 * i)
        robot.pose(EPOCH + 1.0, frames[-1].T_map_cam)
        assert wait_for(lambda: len(sent) == len(frames), 20), (bridge.refused, sent)
        assert not bridge.refused and a.tf_static.keys() == {(p, c) for p, c, _ in MOUNT}
        assert robot.sent["/tf_static"] == 1 and a.child_frame == BASE
        for i, (got, f) in enumerate(zip(sent, frames)):
            assert got.seq == i and np.allclose(got.T_map_cam, f.T_map_cam, atol=1e-6), (got.T_map_cam, f.T_map_cam)


ROBOT_RULE = {"id": "robot", "permission": "allow", "flows": ["ingress", "egress"],
              "messages": ["put", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                           "declare_liveliness_subscriber", "liveliness_query"],
              "key_exprs": ["**", "*/tf_static/*/*/@adv/**"]}


@pytest.mark.parametrize("robot_joins", ["before", "late"])
def test_the_bridge_role_gets_tf_static_from_the_robots_cache_through_the_shipped_access_control(tmp_path, robot_joins):
    """With the topics read through FuseMap's router (no FUSEMAP_ROS2_CONNECT), the `bridge` role's
    rules (deploy/zenoh/router.json5's, generated from fusemap/runtime/access.py; plus, for the
    test, a `robot` user with every right) let the bridge's AdvancedSubscriber read the mount a
    robot put on /tf_static before the bridge started: from its cache when the robot is connected
    first (``before``: the history query), and when the robot joins after the bridge subscribed
    (``late``: a peer that reaches the router only later, its token seen, its key queried)."""
    secrets = tmp_path / "secrets"
    passwords = access.write_credentials(secrets)
    with open(secrets / "users.txt", "a") as f:
        f.write("robot:robot-password\n")
    config = access.router_config(str(secrets / "users.txt"))
    acl = config["access_control"]
    acl["rules"].append(ROBOT_RULE)
    acl["subjects"].append({"id": "robot", "usernames": ["robot"]})
    acl["policies"].append({"id": "robot", "rules": ["robot"], "subjects": ["robot"]})
    (tmp_path / "router.json5").write_text(json.dumps(config))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    robot_config = BusConfig("client", [endpoint], user="robot", password="robot-password")
    bridge_bus = BusConfig("client", [endpoint], user="bridge", password=passwords["bridge"])
    with ExitStack() as stack:
        if robot_joins == "late":                   # a peer retrying its router every 2 s: it joins later
            c = zenoh.Config()
            for path, value in (("mode", "peer"), ("connect/endpoints", [endpoint]), ("connect/exit_on_failure", False),
                                ("connect/timeout_ms", -1), ("connect/retry", {"period_init_ms": 2000, "period_max_ms": 2000}),
                                ("scouting/multicast/enabled", False), ("timestamping/enabled", True),
                                ("transport/auth/usrpwd", {"user": "robot", "password": "robot-password"})):
                c.insert_json5(path, json.dumps(value))
            session = zenoh.open(c)
            stack.callback(session.close)           # closed should open_router fail
        router = open_router([endpoint], config_file=str(tmp_path / "router.json5"), users_file=str(secrets / "users.txt"))
        stack.callback(router.close)
        if robot_joins == "before":
            session = robot_session(robot_config)
            stack.callback(session.close)
        robot = Robot(session, "odometry", base=True)
        robot.mount()
        bridge = Ros2BridgeService(bus=bridge_bus, instance="b1", ros2_job="job1", ros2_bridge_token="t" * 32,
                                   ros2_idle_timeout=0, **robot.bridge_settings())
        stack.callback(bridge.close)
        if robot_joins == "late":
            assert not [str(z) for z in router.info.peers_zid()]           # the robot is not there yet
        assert wait_for(lambda: len(bridge.assembler.tf_static) == len(MOUNT), 20), bridge.refused
        assert bridge.assembler.tf_static.keys() == {(p, c) for p, c, _ in MOUNT} and not bridge.refused

"""The ROS 2 bridge through ``fusemap up`` (the real command line, a subprocess), as docs/ros2.md
tells a user to map a live robot: ``FUSEMAP_ROS2_*`` in the environment and ``--scale
ros2bridge=1``. The test is the robot: its own zenoh router (``rmw_zenohd``: no FuseMap
credentials, as docs/ros2.md "Which router the bridge subscribes on" connects a robot, through
``FUSEMAP_ROS2_CONNECT``) and a node on it that publishes the committed TUM RGB-D sample
(tests/data/tum_freiburg1_rpy: real colour, depth, camera and ground-truth poses) on rmw_zenoh's
keys as rosbags-serialised CDR: rgb8 Image, 16UC1 Image, CameraInfo and nav_msgs Odometry, with
rmw_zenoh's attachment. The bridge, logged in to the stack's router as ``bridge``, makes a live
job through the API, feeds it every frame and ends it when the robot goes quiet; the REST API
shows that job completed with every frame integrated and a map that holds them and objects."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
import yaml

pytest.importorskip("rosbags")

from fusemap.runtime.bus import BusConfig, open_router, open_session, wait_for  # noqa: E402
from fusemap.runtime.settings import Ros2BridgeSettings, env_name  # noqa: E402
from fusemap.sequence.tum import TumSequence  # noqa: E402
from tests.conftest import JOB_ENDED, free_port  # noqa: E402
from tests.ros_robot import ODOM, Robot  # noqa: E402
from tests.stack.test_stack import COMPOSE_FILE, fusemap  # noqa: E402
from tests.waiting import wait_until  # noqa: E402

TUM_SAMPLE = Path(__file__).resolve().parents[1] / "data" / "tum_freiburg1_rpy"


def bridge_counts(api, sent: dict | None = None, frames: int = 0):
    """The bridge's counters in the API's ``/metrics`` (``fusemap_ros2_*``, without labels other
    than the topic); with ``sent`` and ``frames``: them only once they show every message received
    and every frame sent, else None."""
    counts = {}
    for line in api.get("/metrics").text.splitlines():
        if line.startswith("fusemap_ros2_"):
            name, value = line.rsplit(" ", 1)
            topic = name.partition('topic="')[2].partition('"')[0]
            counts[name.partition("{")[0] + (f"[{topic}]" if topic else "")] = float(value)
    if sent is None:
        return counts
    want = {f"fusemap_ros2_messages_total[{t}]": n for t, n in sent.items()}
    want["fusemap_ros2_frames_sent_total"] = frames
    return counts if all(counts.get(k) == v for k, v in want.items()) else None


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
            robot = Robot(node, "odometry")      # RELIABLE + KEEP_ALL publishers (tests/ros_robot.py)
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
                robot.pose(frames[-1].stamp + 0.5, frames[-1].T_map_cam)   # a pose after the last frame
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
                    # every message the robot put reached the bridge, and each frame went to the job
                    ros2 = wait_until(lambda: bridge_counts(api, robot.sent, n), 60,
                                      what=lambda: f"the bridge's metrics ({bridge_counts(api)})")
                    assert ros2["fusemap_ros2_unpaired_total"] == 0 and ros2["fusemap_ros2_jobs_total"] == 1 and \
                        not [k for k in ros2 if "refused" in k or "dropped" in k], ros2
                    assert state["state"] == "completed" and state["error"] is None, (state, ros2)
                    assert {k: state["frames"][k] for k in ("total", "sent", "fused", "integrated", "failed",
                                                             "resent")} == \
                        {"total": n, "sent": n, "fused": n, "integrated": n, "failed": 0, "resent": 0}, (state, ros2)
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

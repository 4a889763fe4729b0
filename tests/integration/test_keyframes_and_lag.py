"""Which frames are mapped (issue 29's live policy), for real on one router: the real 3D worker,
source, fusion, mapper, coordinator and API. A job's keyframe policy skips the frames whose
camera has not moved or turned enough since the last one mapped: exactly the frames
:class:`KeyframeGate` skips offline, counted in the job's ``frames.skipped``, none in the map,
and the job completes. A live job whose frames come faster than fusion fuses them skips those
that waited past its ``max_lag`` (the coordinator's default for live jobs), counted apart, and
completes with every other frame in its map."""

from __future__ import annotations

from contextlib import ExitStack

import numpy as np
import pytest
from fastapi.testclient import TestClient

from fusemap.perception.keyframes import KeyframeGate
from fusemap.runtime.bridge import LiveBridge
from fusemap.runtime.bus import open_session
from fusemap.runtime.wire import frame_message
from fusemap.sim.world import World
from services.api.app import create_app
from tests.conftest import wait_state
from tests.services import start_services


@pytest.fixture
def stack():
    with ExitStack() as s:
        yield s


def test_a_jobs_keyframe_policy_maps_only_the_frames_the_gate_admits(stack, bus_config, tmp_path):
    svc = start_services(stack, bus_config, tmp_path, fusions=("fusion-a",), mappers=("mapper-a",))
    client = stack.enter_context(TestClient(create_app(bus=bus_config, data_root=svc.data)))
    policy = {"keyframe_translation": 0.6, "keyframe_rotation": 60.0}
    frames = list(World.build("miniroom:1", 0, "day").frames(16, 64, 48))
    gate = KeyframeGate(0.6, 60.0)
    keyframes = [f.seq for f in frames if gate.admit(f.T_map_cam, f.stamp)]
    assert 2 <= len(keyframes) <= 12, keyframes                   # some mapped, some skipped

    r = client.post("/jobs", json={"source": "miniroom:1", "mode": "3d",
                                   "options": {"size": "64x48", "time": "day", "frames": 16, "window": 2,
                                               "fusion": policy}})
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    record = wait_state(client, job, timeout=120)
    assert record["state"] == "completed", record
    counts = record["frames"]
    assert (counts["sent"], counts["skipped"], counts["skipped_lag"]) == (16, 16 - len(keyframes), 0), counts
    assert counts["fused"] == counts["integrated"] == len(keyframes), counts
    assert sorted(svc.mappers["mapper-a"].maps[job].seqs) == keyframes
    assert svc.fusions["fusion-a"].metrics.get("frames_skipped_total", reason="keyframe") == 16 - len(keyframes)
    assert client.get(f"/jobs/{job}/map").json()["frames"] == len(keyframes)


def test_a_live_job_behind_its_camera_skips_what_waited_past_its_max_lag_and_maps_the_rest(
        stack, bus_config, tmp_path):
    # one frame fused at a time, and a default lag bound of 0.3 s for live jobs: a burst of 150
    # frames cannot all wait their turn
    svc = start_services(stack, bus_config, tmp_path, fusions=("fusion-a",), mappers=("mapper-a",),
                         mapper_grace=2.0, fusion_settings={"fusion_threads": 1}, live_max_lag=0.3)
    client = stack.enter_context(TestClient(create_app(bus=bus_config, data_root=svc.data)))
    r = client.post("/jobs", json={"source": "live", "mode": "3d"})
    assert r.status_code == 202, r.text
    created = r.json()
    job, token = created["id"], created["bridge_token"]
    assert client.get(f"/jobs/{job}").json()["options"] == {"fusion": {"max_lag": 0.3}}   # the default, shown
    frames = list(World.build("miniroom:1", 0, "day").frames(150, 64, 48))
    session = open_session(bus_config)
    stack.callback(session.close)
    bridge = LiveBridge(session, job, token)
    for f in frames:
        bridge.send(frame_message(job, f))
    bridge.end(len(frames))
    record = wait_state(client, job, timeout=120)
    assert record["state"] == "completed", record
    counts = record["frames"]
    assert counts["skipped"] == counts["skipped_lag"] > 0, counts
    assert counts["fused"] > 0 and counts["fused"] + counts["skipped"] == 150, counts
    mapped = sorted(svc.mappers["mapper-a"].maps[job].seqs)
    assert len(mapped) == counts["fused"] == counts["integrated"], (mapped, counts)
    assert svc.fusions["fusion-a"].metrics.get("frames_skipped_total", reason="lag") == counts["skipped"]

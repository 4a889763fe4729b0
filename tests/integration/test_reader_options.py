"""A recording's reader options over REST (``options.reader``): what the CLI's ``--camera`` did,
a REST job can do too (intrinsics, the TUM camera, depth scale, a bag's topics). The API and the
coordinator check each option's value; the source service, which knows the sequence's layout,
refuses one the layout does not take, naming it. Through the real API, coordinator, source
service and mapper on the test router, with a stand-in fusion."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from fusemap.runtime.bus import wait_for
from proto import FrameMessage, keys
from tests.conftest import wait_state
from tests.integration.test_runner_source import TINY, delivered, pipeline  # noqa: F401  (the fixture)

TUM_SAMPLE = Path(__file__).resolve().parents[1] / "data" / "tum_freiburg1_rpy"


def test_a_recordings_reader_options_travel_with_its_job(pipeline, bus):
    shutil.copytree(TUM_SAMPLE, pipeline.data / "seqs" / "desk_freiburg1")
    source = "seqs/desk_freiburg1"
    intrinsics = []                                       # the K of each frame the source publishes
    bus().declare_subscriber(keys.ALL_JOB_FRAMES, lambda s: intrinsics.append(FrameMessage.decode(s.payload.to_bytes()).K))
    with pipeline.api() as client:
        r = client.post("/jobs", json={"source": source, "mode": "3d",
                                       "options": {"reader": {"intrinsics": [500, 501, 320, 240]}}})
        assert r.status_code == 202, r.text
        job = r.json()["id"]
        assert wait_state(client, job)["frames"] == delivered(5)
        assert wait_for(lambda: len(intrinsics) == 5, 10) and all(np.allclose(K, [[500, 0, 320], [0, 501, 240], [0, 0, 1]])
                                            for K in intrinsics)     # read with the job's intrinsics

        r = client.post("/jobs", json={"source": source, "mode": "3d", "options": {"reader": {"rgb_topic": "/rgb"}}})
        assert r.status_code == 400 and r.json()["field"] == "options.reader.rgb_topic", r.text
        assert "a tum sequence does not take the reader option 'rgb_topic'" in r.json()["error"]
        for reader, field in (({"camera": "freiburg9"}, "options.reader.camera"),
                              ({"intrinsics": [500, 500, 320]}, "options.reader.intrinsics"),
                              ({"rgb_topic": "no spaces allowed"}, "options.reader.rgb_topic"),
                              ({"shutter": 1}, "options.reader")):
            r = client.post("/jobs", json={"source": source, "mode": "3d", "options": {"reader": reader}})
            assert r.status_code == 400 and r.json()["field"] == field, (reader, r.text)
        r = client.post("/jobs", json={**TINY, "options": {**TINY["options"], "reader": {"camera": "freiburg1"}}})
        assert r.status_code == 400 and "unknown option(s) ['reader']" in r.json()["error"], r.text
        assert [j["id"] for j in client.get("/jobs").json()["jobs"]] == [job]      # the refused made no job

"""The source service on a real zenoh router (issue 12, failures 7 and 10, and the re-send of the
delivery protocol): symbolic links out of the data root are refused with messages that name the
source as the client gave it; the frames x pixels cap refuses a job before anything is rendered;
a cancel stops a scene's rendering within about a frame; a re-send publishes exactly the frames
asked for, also from an instance that never streamed the job, and leaves the stream ended."""

from __future__ import annotations

import os
import shutil
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from fusemap.runtime.bus import open_session, payload_bytes, publish, wait_for
from fusemap.types.classes import CLASS_LIST
from proto import Control, ErrorReply, FrameError, FrameMessage, FusedDetections, SourceRequest, SourceStatus, keys
from services.api.app import create_app
from tests.conftest import coordinating
from services.source.main import SourceService
from tests.unit.sequence.test_native import write_sequence
from tests.waiting import assert_stays, wait_until

CAP = 64 * 48 * 10                   # the test services' frames x pixels cap: ten 64x48 frames


class Bus:
    """A session on the test router that asks the source service and watches a job's keys: the
    frames published, the controls, the statuses; while ``answer`` is true it sends back a fused
    message for each frame (as the fusion service does, with no detection)."""

    def __init__(self, bus_config):
        self.session = open_session(bus_config)
        self.frames: list[FrameMessage] = []
        self.controls: list[Control] = []
        self.statuses: list[tuple[float, SourceStatus]] = []
        self.answer = True
        self.subs = [self.session.declare_subscriber(keys.ALL_JOB_FRAMES, self._on_frame),
                     self.session.declare_subscriber(keys.ALL_JOB_CONTROL, self._on_control),
                     self.session.declare_subscriber(keys.ALL_JOB_LIFECYCLE, self._on_control),
                     self.session.declare_subscriber(keys.ALL_JOB_SOURCE, self._on_status)]

    def _on_frame(self, sample) -> None:
        msg = FrameMessage.decode(payload_bytes(sample))
        self.frames.append(msg)
        if self.answer:
            fused = FusedDetections(msg.job, msg.seq, msg.stamp, "3d", np.zeros((0, 3)), np.zeros((0, 3)),
                                    np.zeros((0, len(CLASS_LIST)), np.float32), np.zeros(0, np.float32), [],
                                    timings={"fuse": 0.001})
            publish(self.session, keys.fused(msg.job), fused.encode())

    def _on_control(self, sample) -> None:
        self.controls.append(Control.decode(payload_bytes(sample)))

    def _on_status(self, sample) -> None:
        self.statuses.append((time.monotonic(), SourceStatus.decode(payload_bytes(sample))))

    def ask(self, request: SourceRequest, instance: str = "src1"):
        """The instance's answer to a SourceRequest: a SourceStatus or an ErrorReply. A get that
        comes back at once with no reply found no queryable (an instance started a moment ago,
        not yet known to the router): asked again, for up to 20 s; one that waited its timeout
        out is not (the instance got it: a second ask would be a second request)."""
        deadline = time.monotonic() + 20
        while True:
            t0 = time.monotonic()
            replies = list(self.session.get(keys.source_open(instance), payload=request.encode(), timeout=20))
            if replies or time.monotonic() - t0 >= 5 or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        (reply,) = replies
        if reply.ok is None:
            return ErrorReply.decode(payload_bytes(reply.err))
        return SourceStatus.decode(payload_bytes(reply.ok))

    def seqs(self, job: str) -> list[int]:
        return [f.seq for f in self.frames if f.job == job]

    def actions(self, job: str) -> list[str]:
        return [c.action for c in self.controls if c.job == job]

    def ended(self, job: str) -> bool:
        """The source said it sent the job's last frame (its status ``ended``)."""
        return any(s.job == job and s.state == "ended" for _, s in self.statuses)

    def metric(self, name: str, instance: str = "src1") -> float:
        (reply,) = list(self.session.get(keys.metrics("source", instance), timeout=10))
        for line in payload_bytes(reply.ok).decode().splitlines():
            if not line.startswith("#") and line.split("{")[0].split(" ")[0].endswith(name):
                return float(line.rsplit(" ", 1)[1])
        raise AssertionError(f"no metric {name}")

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


@pytest.fixture
def setup(bus_config, tmp_path):
    """A data root with a 6-frame native sequence ``seqs/run1`` (32x24, its recorded seqs 0, 2,
    4, ...), a folder outside it, a source service ``src1`` with the test cap, and a Bus."""
    data, outside = tmp_path / "data", tmp_path / "outside"
    (data / "seqs").mkdir(parents=True)
    outside.mkdir()
    write_sequence(data / "seqs" / "run1", n=6)
    source = SourceService(bus=bus_config, data_root=data, instance="src1", source_max_job_pixels=CAP)
    bus = Bus(bus_config)

    class Setup:
        pass

    s = Setup()
    s.data, s.outside, s.tmp, s.source, s.bus, s.bus_config = data, outside, tmp_path, source, bus, bus_config
    try:
        yield s
    finally:
        bus.close()
        source.close()


def seq_request(job: str, source: str = "seqs/run1", seqs=None, window: int = 4, **options) -> SourceRequest:
    return SourceRequest(job, source, "sequence", "3d", options, window, 10.0,
                         None if seqs is None else np.asarray(seqs, np.int64))


def copy_run(setup, name: str):
    path = setup.data / "seqs" / name
    shutil.copytree(setup.data / "seqs" / "run1", path)
    return path


def link_out(setup, path) -> None:
    """Move ``path`` out of the data root and leave a symbolic link to it in its place."""
    moved = setup.outside / f"{path.parent.name}-{path.name}"
    shutil.move(str(path), str(moved))
    os.symlink(moved, path)


def no_server_paths(setup, text: str) -> bool:
    return str(setup.tmp) not in text and str(setup.data) not in text and str(setup.outside) not in text


# -- paths ------------------------------------------------------------------------------------

def test_an_rgb_file_or_a_depth_folder_linked_out_of_the_root_is_refused(setup):
    link_out(setup, copy_run(setup, "rgb_link") / "rgb" / "000004.png")
    link_out(setup, copy_run(setup, "depth_link") / "depth")
    for source, words in (("seqs/rgb_link", "seqs/rgb_link/rgb/000004.png: rgb image resolves outside the data root"),
                          ("seqs/depth_link", "seqs/depth_link/depth/000000.png: depth image resolves outside")):
        err = setup.bus.ask(seq_request("j-" + source[5:].replace("_", "-"), source))
        assert isinstance(err, ErrorReply), err
        assert err.code == "refused" and err.field == "source" and err.message.startswith(words), err
        assert no_server_paths(setup, err.message), err.message
    assert not setup.source.streams and not setup.bus.frames            # nothing was streamed


def test_links_that_stay_inside_the_root_are_accepted(setup):
    run = copy_run(setup, "linked")
    store = setup.data / "store"
    store.mkdir()
    shutil.move(str(run / "depth"), str(store / "depth"))
    os.symlink(store / "depth", run / "depth")
    os.symlink(run, setup.data / "seqs" / "alias")
    status = setup.bus.ask(seq_request("jalias", "seqs/alias"))
    assert isinstance(status, SourceStatus) and status.frames_total == 6, status
    assert wait_for(lambda: setup.source.streams["jalias"].state == "ended", 20)
    # the last frames may still be on their way to this test's subscriber when the stream ends
    assert wait_for(lambda: setup.bus.seqs("jalias") == list(range(6)), 10), setup.bus.seqs("jalias")


def test_the_api_answers_403_for_a_linked_file_and_names_no_server_path(setup, monkeypatch):
    link_out(setup, copy_run(setup, "api_link") / "rgb" / "000000.png")
    monkeypatch.setenv("FUSEMAP_JOBS_STATE_DIR", str(setup.tmp / "jobs"))
    # no fusion or mapper instance to wait for: the job waits 0.5 s for them (source_wait), not 5,
    # once the coordinator sees the source service
    with coordinating(setup.bus_config, source_wait=0.5) as c, \
            TestClient(create_app(bus=setup.bus_config, data_root=setup.data)) as client:
        wait_until(lambda: c.coordinator._sources.ids("source"), 10, what="the coordinator sees the source service")
        r = client.post("/jobs", json={"source": "seqs/api_link", "mode": "3d"})
    assert r.status_code == 403 and r.json()["field"] == "source", r.text
    assert "outside the data root" in r.json()["error"] and no_server_paths(setup, r.text)
    assert "seqs/api_link/rgb/000000.png" in r.json()["error"]           # the linked file, as the client names it


def test_messages_name_the_source_as_given_never_the_servers_path(setup):
    err = setup.bus.ask(seq_request("jdot", "."))
    assert isinstance(err, ErrorReply) and err.code == "bad_sequence", err
    assert err.message.startswith(".: not a recognised sequence") and no_server_paths(setup, err.message)
    err = setup.bus.ask(seq_request("jup", "seqs/../../outside"))
    assert err.code == "refused" and "'seqs/../../outside'" in err.message and no_server_paths(setup, err.message)
    # a stream that fails on a damaged image: the job's error names the file relative to the root
    run = copy_run(setup, "damaged")
    png = run / "rgb" / "000006.png"                                  # the frame at position 3
    png.write_bytes(png.read_bytes()[:-20])
    assert isinstance(setup.bus.ask(seq_request("jdamaged", "seqs/damaged")), SourceStatus)
    assert wait_for(lambda: setup.source.streams["jdamaged"].state == "failed", 20)
    error = setup.source.streams["jdamaged"].error
    assert error == "seqs/damaged/rgb/000006.png: PNG file is truncated (no IEND chunk at its end)", error
    assert wait_for(lambda: any(s.job == "jdamaged" and s.state == "failed" for _, s in setup.bus.statuses), 5)
    failed = [s for _, s in setup.bus.statuses if s.job == "jdamaged" and s.state == "failed"]
    assert failed[0].error == error and no_server_paths(setup, failed[0].error)


# -- the frames x pixels cap -------------------------------------------------------------------

def test_the_pixel_cap_refuses_a_job_before_anything_is_rendered_or_read(setup):
    cache = setup.data / "cache"
    cases = [({"frames": 11, "size": "64x48"}, "options.frames"),
             ({"size": "640x480"}, "options.size"),                   # miniroom:1's 60 frames by default
             ({"frames": 2000, "size": "1920x1440"}, "options.frames")]
    for options, field in cases:
        err = setup.bus.ask(SourceRequest("jbig", "miniroom:1", "synthetic", "3d", options))
        assert isinstance(err, ErrorReply) and err.code == "bad_request" and err.field == field, (options, err)
        assert f"more than the {CAP:,} one job may stream (FUSEMAP_SOURCE_MAX_JOB_PIXELS)" in err.message, err
        assert not cache.exists()                                     # nothing rendered, no cache folder
    assert "2000 frames of 1920x1440 are 5,529,600,000 pixels" in err.message
    ok = setup.bus.ask(SourceRequest("jsmall", "miniroom:1", "synthetic", "3d", {"frames": 10, "size": "64x48"}))
    assert isinstance(ok, SourceStatus) and ok.frames_total == 10, ok
    write_sequence(setup.data / "seqs" / "long", n=41)                # 41 x 32 x 24 = 31,488 > 30,720
    err = setup.bus.ask(seq_request("jlong", "seqs/long"))
    assert err.code == "bad_request" and err.field == "source", err
    assert err.message.startswith("seqs/long: 41 frames of 32x24 are 31,488 pixels") and "MAX_JOB_PIXELS" in err.message
    assert "jbig" not in setup.source.streams and "jlong" not in setup.source.streams


# -- prompt cancel -----------------------------------------------------------------------------

def test_a_cancel_stops_the_rendering_of_a_scene_within_a_frame(bus_config, tmp_path):
    data = tmp_path / "data"
    source = SourceService(bus=bus_config, data_root=data, instance="src9")
    bus = Bus(bus_config)
    try:
        options = {"frames": 60, "size": "640x480", "time": "day"}
        status = bus.ask(SourceRequest("jrender", "office:2", "synthetic", "3d", options), "src9")
        assert isinstance(status, SourceStatus) and status.state == "opening" and status.frames_total == 60, status
        cache = data / "cache" / "synthetic" / "office_2-s0-640x480-f60-day"
        lines = lambda: len((cache / "frames.jsonl").read_text().splitlines()) if (cache / "frames.jsonl").exists() else 0
        assert wait_for(lambda: lines() >= 3, 60)                     # rendering is under way
        rendered = lines()
        t0 = time.monotonic()
        publish(bus.session, keys.lifecycle("jrender"), Control("jrender", "cancel").encode())
        assert wait_for(lambda: any(s.job == "jrender" and s.state == "cancelled" for _, s in bus.statuses), 10)
        took = next(t for t, s in bus.statuses if s.job == "jrender" and s.state == "cancelled") - t0
        print(f"\ncancelled {took:.2f} s after the cancel, {rendered} -> {lines()} of 60 frames rendered")
        assert took < 1.0, took
        renderer = source.streams["jrender"].thread                   # it renders the scene, then streams
        renderer.join(timeout=10)
        assert not renderer.is_alive()                                # rendering stopped ...
        assert lines() <= rendered + 3 and lines() < 60               # ... within about a frame
        assert not (cache / "sequence.json").exists()                 # the half-written cache is not complete
        assert bus.seqs("jrender") == [] and bus.actions("jrender") == ["cancel"]      # its own cancel; no start
    finally:
        bus.close()
        source.close()


# -- re-send -----------------------------------------------------------------------------------

def _stream_to_the_end(setup, job: str, **kw) -> list[FrameMessage]:
    status = setup.bus.ask(seq_request(job, **kw))
    assert isinstance(status, SourceStatus), status
    assert wait_for(lambda: setup.bus.ended(job), 20)
    assert wait_for(lambda: setup.source.streams[job].state == "ended", 5)
    # frames and statuses reach the recorder on different keys: the last frames may still be on their way
    sent = setup.source.streams[job].frames_sent
    wait_until(lambda: len(setup.bus.seqs(job)) == sent, 10, what=lambda: f"{job}'s {sent} frames recorded: "
                                                                          f"{setup.bus.seqs(job)}")
    return [f for f in setup.bus.frames if f.job == job]


def test_a_resend_publishes_exactly_the_frames_asked_for_and_leaves_the_stream_ended(setup):
    first = _stream_to_the_end(setup, "jre")
    assert [f.seq for f in first] == list(range(6))                   # positions, not the recorded 0, 2, 4, ...
    assert setup.bus.actions("jre") == []                  # the job's controls are the coordinator's, not the source's
    status = setup.bus.ask(seq_request("jre", seqs=[4, 1]))
    assert isinstance(status, SourceStatus) and status.state == "ended" and status.frames_sent == 6, status
    assert wait_for(lambda: len(setup.bus.seqs("jre")) == 8, 20)
    stream = setup.source.streams["jre"]
    wait_until(lambda: not stream.resends, 5, what="the re-send done")
    assert setup.bus.metric("frames_resent_total") == 2              # it published two: none is still on its way
    again = [f for f in setup.bus.frames if f.job == "jre"][6:]
    assert [f.seq for f in again] == [1, 4]                           # exactly those, in order, once
    for f in again:
        assert np.array_equal(f.rgb, first[f.seq].rgb) and np.array_equal(f.depth, first[f.seq].depth)
    assert setup.bus.actions("jre") == []
    assert stream.state == "ended" and stream.frames_sent == 6
    assert wait_for(lambda: [s.state for _, s in setup.bus.statuses if s.job == "jre"][-1] == "ended", 5)


def test_a_resend_waits_for_the_window(setup):
    _stream_to_the_end(setup, "jwin")
    setup.bus.answer = False                                          # nothing is fused any more
    assert isinstance(setup.bus.ask(seq_request("jwin", seqs=[0, 2, 3, 5], window=2)), SourceStatus)
    assert wait_for(lambda: len(setup.bus.seqs("jwin")) == 8, 10)
    # two in flight, no more: what is tested is that nothing more is sent while the window is
    # full, so the recorder is watched for half a second
    assert_stays(lambda: setup.bus.seqs("jwin")[6:] == [0, 2], 0.5,
                 what=lambda: f"the re-send held by its window of 2: {setup.bus.seqs('jwin')[6:]}")
    fused = FusedDetections("jwin", 0, 0.0, "3d", np.zeros((0, 3)), np.zeros((0, 3)),
                            np.zeros((0, len(CLASS_LIST)), np.float32), np.zeros(0, np.float32), [])
    publish(setup.bus.session, keys.fused("jwin"), fused.encode())
    assert wait_for(lambda: len(setup.bus.seqs("jwin")) == 9, 10)
    assert_stays(lambda: setup.bus.seqs("jwin")[6:] == [0, 2, 3], 0.3,       # one fused, one more sent
                 what=lambda: f"one more frame for the one fused: {setup.bus.seqs('jwin')[6:]}")


def test_a_frame_fusion_could_not_fuse_leaves_the_window(setup):
    """Fusion answers a frame it cannot fuse with a FrameError, not a fused message: that frees
    its place in the window too, so a job whose every frame fails ends at once (it used to stall
    for the stall timeout)."""
    setup.bus.answer = False                                          # fusion fuses nothing...
    errors = open_session(setup.bus_config)
    sub = errors.declare_subscriber(keys.ALL_JOB_FRAMES, lambda sample: publish(
        errors, keys.frame_errors("jerr"), FrameError("jerr", FrameMessage.decode(payload_bytes(sample)).seq,
                                                      "fusion", "ValueError: zero-size array").encode()))
    try:                                                              # ...and says so for each frame
        t0 = time.monotonic()
        assert isinstance(setup.bus.ask(seq_request("jerr", window=2)), SourceStatus)
        # frames and statuses reach the recorder on different keys, in no fixed order between them
        assert wait_for(lambda: setup.bus.ended("jerr") and len(setup.bus.seqs("jerr")) >= 6, 10)
        assert setup.bus.seqs("jerr") == list(range(6)) and time.monotonic() - t0 < 5    # stall timeout: 10 s
        assert setup.source.streams["jerr"].state == "ended"
    finally:
        sub.undeclare()
        errors.close()


def test_a_window_stalled_by_a_fusion_that_lost_its_frames_publishes_them_again(setup, monkeypatch):
    """Fusion killed with frames 0 and 1 in hand: nothing is fused, the window (2) stays full;
    after REPUBLISH_AFTER seconds (1.5 here, 5 in the service) the source publishes the frames in
    flight again, the fusion that came back fuses them, and the stream goes on to its end instead
    of stalling."""
    monkeypatch.setattr("services.source.main.REPUBLISH_AFTER", 1.5)
    from services.source.main import REPUBLISH_AFTER

    setup.bus.answer = False                                          # the first fusion took them and died
    t0 = time.monotonic()
    assert isinstance(setup.bus.ask(seq_request("jlost", window=2)), SourceStatus)
    assert wait_for(lambda: setup.bus.seqs("jlost") == [0, 1], 5)
    setup.bus.answer = True                                           # the restarted fusion fuses what comes
    assert wait_for(lambda: setup.bus.ended("jlost"), REPUBLISH_AFTER + 10)
    assert REPUBLISH_AFTER <= time.monotonic() - t0 < 10.0            # well before the stall timeout (10 s)
    assert setup.bus.seqs("jlost") == [0, 1, 0, 1, 2, 3, 4, 5]        # only the lost ones again, once
    assert setup.source.streams["jlost"].state == "ended"
    assert setup.bus.metric("frames_republished_total") == 2


def test_seqs_outside_the_source_are_refused_naming_seqs(setup):
    _stream_to_the_end(setup, "jout")
    err = setup.bus.ask(seq_request("jout", seqs=[2, 6, 9]))
    assert isinstance(err, ErrorReply) and err.code == "bad_request" and err.field == "seqs", err
    assert "seqs 6, 9 are outside the source's frames (0..5 of 6)" in err.message
    # refused before a re-send starts: nothing was or will be published again
    assert setup.source.streams["jout"].resends == [] and setup.source.metrics.get("frames_resent_total") == 0
    assert setup.bus.seqs("jout") == list(range(6))


def test_an_instance_that_never_streamed_the_job_resends_from_the_source(setup):
    first = _stream_to_the_end(setup, "jmove")
    other = SourceService(bus=setup.bus_config, data_root=setup.data, instance="src2", source_max_job_pixels=CAP)
    try:
        status = setup.bus.ask(seq_request("jmove", seqs=[5, 3]), "src2")
        assert isinstance(status, SourceStatus), status
        assert (status.instance, status.state, status.frames_total, status.frames_sent) == ("src2", "ended", 6, 6)
        assert wait_for(lambda: len(setup.bus.seqs("jmove")) == 8, 20)
        again = [f for f in setup.bus.frames if f.job == "jmove"][6:]
        assert [f.seq for f in again] == [3, 5] and np.array_equal(again[1].rgb, first[5].rgb)
        assert setup.bus.actions("jmove") == []
        err = setup.bus.ask(seq_request("jnew", seqs=[7]), "src2")     # checked against the opened source
        assert err.field == "seqs" and "7" in err.message
        # a scene the instance never rendered: rendered into its cache, then re-sent
        scene = SourceRequest("jscene", "miniroom:1", "synthetic", "3d", {"frames": 4, "size": "32x24"},
                              seqs=np.array([2], np.int64))
        status = setup.bus.ask(scene, "src2")
        assert isinstance(status, SourceStatus) and status.frames_total == 4 and status.state == "ended", status
        assert wait_for(lambda: setup.bus.seqs("jscene") == [2], 30)
        assert setup.bus.actions("jscene") == []
        assert setup.bus.metric("frames_resent_total", "src2") == 3
    finally:
        other.close()

"""The fusion service on a real zenoh router with the real detector workers (services/*/main.py,
the committed ONNX models) on loopback: a job is handed to fusion on its owner key, with its mode,
and only the jobs handed to it reach it; each frame is sent to
the branches the mode needs and the FusedDetections come back on the job's fused key; malformed
frames, frames of another job's key and repeated frames are counted and skipped; a frame that cannot be
fused gives a FrameError on the job's errors key, and a frame sent again after it was fused is
published again from the replay cache (fused again once evicted)."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

from fusemap.runtime.bus import payload_bytes, publish, wait_for
from fusemap.runtime.wire import frame_message
from fusemap.sim.world import World
from fusemap.types.classes import CLASS_LIST
from fusemap.runtime.ownership import NotHandedOver, hand_over
from proto import Control, Detections2D, ErrorReply, FrameError, FusedDetections, keys
from services.detector2d.main import Detector2DService
from services.detector3d.main import Detector3DService
from services.fusion.main import FusionService
from tests.owners import give, tell
from tests.waiting import assert_stays

C = len(CLASS_LIST)


@pytest.fixture(scope="module")
def frames():
    """Two rendered frames of a small synthetic scene (320x240), as fusemap.sim makes them."""
    return list(World.build("office:5", 0, "day").frames(2, 320, 240))


@pytest.fixture
def services(bus_config):
    """Real detector workers and the fusion service, all connected to the test router."""
    started = []
    try:
        for make in (lambda: Detector2DService(bus=bus_config, instance="d2-1"),
                     lambda: Detector3DService(bus=bus_config, instance="d3-1"),
                     lambda: FusionService(bus=bus_config, instance="fusion-1", branch_deadline=60.0)):
            started.append(make())
        yield started[-1]
    finally:
        for s in reversed(started):
            s.close()


class Fused:
    """Collects the FusedDetections published on one job's fused key."""

    def __init__(self, session, job: str):
        self.lock = threading.Lock()
        self.messages: list[FusedDetections] = []
        self.raw: list[bytes] = []                      # the payloads as they came
        self.sub = session.declare_subscriber(keys.fused(job), self._on)

    def _on(self, sample) -> None:
        payload = payload_bytes(sample)
        msg = FusedDetections.decode(payload)
        with self.lock:
            self.messages.append(msg)
            self.raw.append(payload)

    def seqs(self) -> list[int]:
        with self.lock:
            return sorted(m.seq for m in self.messages)


def _start(session, fusion: FusionService, job: str, mode: str, **options) -> None:
    """Hand the job to fusion as the coordinator does (its owner key, with the mode and fusion
    ``options``): once it answers, its frames subscriber for the job is declared."""
    owned = give(session, fusion, job, mode=mode, **options)
    assert (owned.job, owned.instance, owned.action) == (job, fusion.instance, "start")
    assert fusion.job_settings[job].mode == mode


def _valid(msg: FusedDetections, job: str, seq: int, mode: str) -> None:
    n = len(msg.scores)
    assert (msg.job, msg.seq, msg.mode) == (job, seq, mode)
    assert n > 0 and msg.centroids.shape == (n, 3) and msg.extents.shape == (n, 3) and msg.probs.shape == (n, C)
    assert np.isfinite(msg.centroids).all() and (msg.extents > 0).all()
    assert np.allclose(msg.probs.sum(axis=1), 1.0, atol=1e-4) and ((msg.scores >= 0) & (msg.scores <= 1)).all()
    assert len(msg.provenance) == n and msg.late == []


def test_fusion_fuses_the_real_branches_and_publishes_on_the_jobs_fused_key(services, bus, frames):
    fusion, client = services, bus()
    fused = Fused(client, "job1")
    _start(client, fusion, "job1", "fused+propsel")
    for f in frames:
        publish(client, keys.frames("job1"), frame_message("job1", f).encode())
    assert wait_for(lambda: fused.seqs() == [0, 1], 120), fused.seqs()
    for msg in sorted(fused.messages, key=lambda m: m.seq):
        _valid(msg, "job1", msg.seq, "fused+propsel")
        assert {"detector2d", "detector3d", "wait", "fuse"} <= set(msg.timings)
        assert set(msg.provenance) <= {"2d", "3d", "both"}
    assert fusion.metrics.get("frames_fused_total") == 2 and fusion.metrics.get("frame_errors_total") == 0
    assert fusion.dispatch["detector2d"].workers == ["d2-1"] and fusion.dispatch["detector3d"].workers == ["d3-1"]

    only3d = Fused(client, "job2")                                   # another job, another mode, one branch
    _start(client, fusion, "job2", "3d")
    publish(client, keys.frames("job2"), frame_message("job2", frames[1]).encode())
    assert wait_for(lambda: only3d.seqs() == [1], 60)
    _valid(only3d.messages[0], "job2", 1, "3d")
    assert "detector2d" not in only3d.messages[0].timings and fused.seqs() == [0, 1]


def test_malformed_misaddressed_and_repeated_frames_are_counted_and_skipped(services, bus, frames):
    fusion, client = services, bus()
    fused = Fused(client, "job3")
    _start(client, fusion, "job3", "3d")
    publish(client, keys.frames("job3"), b"\x00\x01 not msgpack")                      # malformed
    publish(client, keys.frames("job3"), frame_message("other", frames[0]).encode())   # another job's frame
    publish(client, keys.frames("job3"), frame_message("job3", frames[0]).encode())
    publish(client, keys.frames("job3"), frame_message("job3", frames[0]).encode())    # the same frame again
    assert wait_for(lambda: fusion.metrics.get("bad_messages_total", key="frames") == 2, 10)
    assert wait_for(lambda: fused.seqs() == [0], 60), fused.seqs()
    _valid(fused.messages[0], "job3", 0, "3d")
    assert wait_for(lambda: fusion.metrics.get("duplicate_frames_total") == 1, 10)
    assert fusion.metrics.get("frames_received_total") == 1 and fusion.metrics.get("frames_fused_total") == 1


def test_only_the_jobs_handed_to_it_reach_fusion_and_only_until_they_end(services, bus, frames):
    """Fusion subscribes the frames of the jobs the coordinator handed to it, nothing else: a
    frame of a job nobody was given reaches no one (no FrameError, nothing counted); once the job
    is handed over its frames are fused in its mode; once it has ``ended`` its frames reach fusion
    no more and what was kept of it (settings, token, replays) is dropped. A start that names
    another instance as the owner is refused, naming the owners field."""
    session = bus()
    fused = Fused(session, "early")
    errors = []
    errors_sub = session.declare_subscriber(keys.frame_errors("early"), lambda s: errors.append(s))
    frame = frames[0]
    publish(session, keys.frames("early"), frame_message("early", frame).encode())   # nobody owns it yet
    assert_stays(lambda: services.metrics.get("frames_received_total") == 0 and fused.seqs() == [] and not errors, 1.0)

    _start(session, services, "early", "3d")
    publish(session, keys.frames("early"), frame_message("early", frame).encode())
    assert wait_for(lambda: fused.seqs() == [frame.seq], 60), fused.seqs()
    _valid(fused.messages[0], "early", frame.seq, "3d")
    assert "detector2d" not in fused.messages[0].timings      # the 3d mode asks the 3D branch only
    assert services.job_keys.jobs() == ["early"] and services.metrics.get("frames_received_total") == 1

    assert tell(session, services, "early", "ended").action == "ended"
    assert services.job_keys.jobs() == [] and "early" not in services.job_settings and not services.replay
    publish(session, keys.frames("early"), frame_message("early", frames[1]).encode())
    assert_stays(lambda: services.metrics.get("frames_received_total") == 1 and fused.seqs() == [frame.seq], 1.0)
    assert not errors
    errors_sub.undeclare()

    foreign = Control("other", "start", {"mode": "3d"}, owners={"fusion": "fusion-9"})
    with pytest.raises(NotHandedOver, match="owners: the start names fusion-9 fusion instance as the job's owner"):
        hand_over(session, "fusion", services.instance, foreign, 5.0)
    assert "other" not in services.job_settings


class _NonFinite:
    """A user's 3D model that goes wrong: its first proposal's centroid is NaN."""

    def __init__(self, model):
        self.model, self.method = model, model.method

    def detect(self, *a, **kw):
        props, seg = self.model.detect(*a, **kw)
        centroids = props.centroids.copy()
        centroids[0] = np.nan
        return dataclasses.replace(props, centroids=centroids), seg


def test_a_frame_that_cannot_be_fused_gives_a_frame_error_and_is_fused_again_when_sent_again(bus_config, bus, frames):
    """A 3D worker whose model gives a NaN centroid: its reply fails fusion's checks, so fusion
    publishes a FrameError naming the field on the job's errors key, publishes no fused message,
    and tries a re-sent frame again (nothing of a failed frame is kept for replay)."""
    from fusemap.models.registry import load_3d

    started = []
    try:
        started.append(Detector3DService(bus=bus_config, instance="d3-nan", model=_NonFinite(load_3d("segments"))))
        started.append(FusionService(bus=bus_config, instance="fusion-nan", branch_deadline=60.0))
        fusion, client = started[-1], bus()
        fused, errors, lock = Fused(client, "bad"), [], threading.Lock()

        def on_error(sample) -> None:
            with lock:
                errors.append(FrameError.decode(payload_bytes(sample)))

        client.declare_subscriber(keys.frame_errors("bad"), on_error)
        _start(client, fusion, "bad", "3d")
        publish(client, keys.frames("bad"), frame_message("bad", frames[0]).encode())
        assert wait_for(lambda: len(errors) == 1, 60)
        (err,) = errors
        assert (err.job, err.seq, err.stage) == ("bad", frames[0].seq, "fusion")
        assert "centroids" in err.error and "non-finite" in err.error, err.error
        assert fusion.metrics.get("frame_errors_total") == 1 and fusion.metrics.get("frames_fused_total") == 0
        publish(client, keys.frames("bad"), frame_message("bad", frames[0]).encode())     # sent again: tried again
        assert wait_for(lambda: len(errors) == 2, 60)
        assert errors[1].seq == frames[0].seq and fusion.metrics.get("frame_errors_total") == 2
        assert fusion.metrics.get("frames_received_total") == 2 and fusion.metrics.get("frames_replayed_total") == 0
        assert fused.seqs() == [] and ("bad", frames[0].seq) not in fusion.fusing
    finally:
        for svc in reversed(started):
            svc.close()


def test_a_frame_sent_again_is_published_again_from_the_replay_cache_and_fused_again_once_evicted(services, bus,
                                                                                                  frames):
    fusion, client = services, bus()
    fused = Fused(client, "again")
    _start(client, fusion, "again", "3d")
    publish(client, keys.frames("again"), frame_message("again", frames[0]).encode())
    assert wait_for(lambda: fused.seqs() == [0], 60)
    first = fused.raw[0]
    assert fusion.replay_bytes == len(first) and fusion.metrics.get("frames_fused_total") == 1
    publish(client, keys.frames("again"), frame_message("again", frames[0]).encode())  # a re-send
    assert wait_for(lambda: fused.seqs() == [0, 0], 10)
    assert fused.raw[1] == first                                            # the very bytes, not fused again
    assert fusion.metrics.get("frames_fused_total") == 1 and fusion.metrics.get("frames_replayed_total") == 1
    assert fusion.metrics.get("frames_received_total") == 1

    fusion.REPLAY_BYTES = bound = len(first) + 1                            # room for frame 0's message, not two
    publish(client, keys.frames("again"), frame_message("again", frames[1]).encode())
    assert wait_for(lambda: fused.seqs() == [0, 0, 1], 60)
    second = fused.raw[2]
    assert ("again", 0) not in fusion.replay and fusion.replay_bytes <= bound       # the oldest went first
    assert list(fusion.replay) == ([("again", 1)] if len(second) <= bound else [])
    publish(client, keys.frames("again"), frame_message("again", frames[0]).encode())  # evicted: fused again
    assert wait_for(lambda: fused.seqs() == [0, 0, 0, 1], 60)
    assert fusion.metrics.get("frames_fused_total") == 3 and fusion.metrics.get("frames_replayed_total") == 1
    again = [m for m in fused.messages if m.seq == 0]
    assert np.array_equal(again[2].centroids, again[0].centroids) and np.array_equal(again[2].probs, again[0].probs)
    assert list(fusion.replay) == [("again", 0)]


class _PredictOnly:
    """A 3D model as an older worker runs it: proposals only, no segmentation in its replies."""

    def __init__(self, model):
        self.model, self.method = model, model.method

    def predict(self, *a, **kw):
        return self.model.predict(*a, **kw)


class _WrongGrid:
    """A 3D model whose replies carry a segmentation on a grid other than the frame's."""

    def __init__(self, model):
        self.model, self.method = model, model.method

    def detect(self, *a, **kw):
        props, seg = self.model.detect(*a, **kw)
        seg.stride = 2
        return props, seg


@pytest.mark.parametrize("worker", ["segmentation", "none", "wrong-grid"])
def test_fusion_reuses_the_3d_branchs_segmentation_and_segments_itself_without_it(bus_config, bus, frames, worker,
                                                                                  monkeypatch):
    """With the 3D branch's segmentation in its reply the fusion segments nothing and fuses
    exactly what fusing with its own segmentation gives; a reply without one (an older worker)
    or with one that does not fit the frame (counted) makes it segment the frame itself."""
    from fusemap.models.registry import load_2d, load_3d
    from fusemap.perception import fusion as fusion_lib
    from fusemap.perception.fusion import FusionSettings, fuse_frame
    from fusemap.runtime.wire import frame_from_message
    from proto import FrameMessage

    calls = []
    real = fusion_lib.segment_depth

    def counting(*a, **kw):
        calls.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(fusion_lib, "segment_depth", counting)
    model3d = load_3d()
    model = {"segmentation": model3d, "none": _PredictOnly(model3d), "wrong-grid": _WrongGrid(model3d)}[worker]
    started = []
    try:
        for make in (lambda: Detector2DService(bus=bus_config, instance="d2-s"),
                     lambda: Detector3DService(bus=bus_config, instance="d3-s", model=model),
                     lambda: FusionService(bus=bus_config, instance="fusion-s", branch_deadline=60.0)):
            started.append(make())
        fusion, client = started[-1], bus()
        fused = Fused(client, "seg")
        _start(client, fusion, "seg", "fused")
        for f in frames:
            publish(client, keys.frames("seg"), frame_message("seg", f).encode())
        assert wait_for(lambda: fused.seqs() == [0, 1], 120), fused.seqs()
    finally:
        for s in reversed(started):
            s.close()
    assert len(calls) == (0 if worker == "segmentation" else len(frames))
    assert fusion.metrics.get("bad_segmentations_total") == (len(frames) if worker == "wrong-grid" else 0)
    d2, d3 = load_2d(), load_3d()
    for msg in sorted(fused.messages, key=lambda m: m.seq):
        _valid(msg, "seg", msg.seq, "fused")
        f = frame_from_message(FrameMessage.decode(frame_message("seg", frames[msg.seq]).encode()))
        want, _ = fuse_frame(f.depth, f.K, f.T_map_cam, FusionSettings(mode="fused"),
                              d2.predict(f.rgb, f.depth), d3.predict(f.depth, f.K, f.T_map_cam))
        assert np.array_equal(msg.centroids, want.centroids) and np.array_equal(msg.extents, want.extents)
        assert np.array_equal(msg.probs, want.probs) and msg.provenance == [str(p) for p in want.provenance]
        assert "depthseg" in msg.timings


def test_a_worker_answers_a_frame_whose_array_header_declares_an_absurd_shape(bus_config, bus, frames):
    """An rgb header of 4294967296 x 4294967296 x 3 (numpy's product wraps to 0, so zero bytes of
    data used to 'fit' it and the decoder failed outside its checks): an error reply naming the
    field, a counted bad message, and the worker still answers the next frame."""
    import msgpack

    worker = Detector2DService(bus=bus_config, instance="d2-absurd")
    client = bus()
    try:
        body = msgpack.unpackb(frame_message("jobx", frames[0]).encode(), raw=False)
        body["rgb"]["shape"], body["rgb"]["data"] = [4294967296, 4294967296, 3], b""
        key = keys.worker_infer("detector2d", "d2-absurd")
        replies = []
        assert wait_for(lambda: replies.extend(client.get(key, payload=msgpack.packb(body, use_bin_type=True),
                                                          timeout=10)) or replies, 20)
        (reply,) = replies
        err = ErrorReply.decode(payload_bytes(reply.err))
        assert err.field == "rgb" and "do not fill shape" in err.message
        assert worker.metrics.get("bad_messages_total", key="infer") == 1
        (ok,) = list(client.get(key, payload=frame_message("jobx", frames[0]).encode(), timeout=60))
        assert ok.ok is not None and Detections2D.decode(payload_bytes(ok.ok)).seq == frames[0].seq
    finally:
        worker.close()

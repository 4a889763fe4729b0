"""Every number that comes from outside is bounded by the contract (issue 30, failure 3): a seq
is at most proto.MAX_SEQ (2**53 - 1, the largest integer a JSON client such as the viewer holds
exactly), in every message that carries one."""

from __future__ import annotations

import numpy as np
import pytest

from proto import (
    MAX_SEQ, Control, FrameError, FrameMessage, FusedDetections, MapSnapshot, MapUpdate, ProtoError, SourceRequest,
)
from proto.messages import MAX_TOKEN

C = 31
TOO_BIG = MAX_SEQ + 1


def frame(seq: int) -> FrameMessage:
    K = np.array([[100.0, 0, 16], [0, 100.0, 12], [0, 0, 1]])
    return FrameMessage("j1", seq, 0.0, np.zeros((24, 32, 3), np.uint8), np.zeros((24, 32), np.uint16), K, np.eye(4))


def fused(seq: int) -> FusedDetections:
    return FusedDetections("j1", seq, 0.0, "3d", np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, C), np.float32),
                           np.zeros(0, np.float32), [])


def test_max_seq_is_the_largest_integer_a_json_client_holds_exactly():
    assert MAX_SEQ == 2**53 - 1 and float(MAX_SEQ) == MAX_SEQ and float(MAX_SEQ + 2) != MAX_SEQ + 2


@pytest.mark.parametrize("make,cls", [(frame, FrameMessage), (fused, FusedDetections),
                                      (lambda q: FrameError("j1", q, "fusion", "x"), FrameError),
                                      (lambda q: MapUpdate("j1", q, [], []), MapUpdate)])
def test_a_seq_beyond_the_bound_is_refused_naming_it(make, cls):
    assert cls.decode(make(MAX_SEQ).encode()).seq == MAX_SEQ
    for seq in (TOO_BIG, 2**63 - 1):
        with pytest.raises(ProtoError) as e:
            cls.decode(make(seq).encode())
        assert e.value.field == "seq" and str(MAX_SEQ) in str(e.value)


def test_seq_lists_and_counts_are_bounded_too():
    with pytest.raises(ProtoError) as e:
        Control.decode(Control("j1", "end-of-stream", frames=TOO_BIG).encode())
    assert e.value.field == "frames"
    with pytest.raises(ProtoError) as e:
        Control.decode(Control("j1", "end-of-stream", frames=3, skip=np.array([1, TOO_BIG])).encode())
    assert e.value.field == "skip"
    with pytest.raises(ProtoError) as e:
        Control.decode(Control("j1", "end-of-stream", frames=3, token="t" * (MAX_TOKEN + 1)).encode())
    assert e.value.field == "token" and str(MAX_TOKEN) in str(e.value)
    with pytest.raises(ProtoError) as e:
        SourceRequest.decode(SourceRequest("j1", "office:1", "synthetic", seqs=np.array([TOO_BIG])).encode())
    assert e.value.field == "seqs"
    with pytest.raises(ProtoError) as e:
        MapSnapshot.decode(MapSnapshot("j1", [], frames=1, complete=False, missing=np.array([TOO_BIG])).encode())
    assert e.value.field == "missing"


def test_a_fused_messages_progress_is_read_without_its_detections_and_checked_alike():
    from proto import FusedProgress

    msg = FusedDetections("j1", 7, 0.0, "3d", np.zeros((1, 3)), np.ones((1, 3)), np.full((1, C), 1 / C, np.float32),
                          np.ones(1, np.float32), ["3d"], late=["detector2d"], timings={"fuse": 0.25})
    p = FusedProgress.decode(msg.encode())
    assert (p.job, p.seq, p.timings, p.late) == ("j1", 7, {"fuse": 0.25}, ["detector2d"])
    bad = FusedDetections("j1", 7, 0.0, "3d", np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, C), np.float32),
                          np.zeros(0, np.float32), [], timings={"fuse": -1.0})
    with pytest.raises(ProtoError) as e:
        FusedProgress.decode(bad.encode())
    assert e.value.field == "timings.fuse"
    with pytest.raises(ProtoError) as e:
        FusedProgress.decode(fused(TOO_BIG).encode())
    assert e.value.field == "seq"

"""The wire contract: every message round-trips, and every malformed one is rejected with an
error naming the bad field."""

from __future__ import annotations

import dataclasses

import zlib

import msgpack
import numpy as np
import pytest

import proto
from proto import ProtoError, keys
from proto.messages import Detection2D, MapObject

C = 31


def _probs(n, rng):
    p = rng.random((n, C)).astype(np.float32)
    return (p / p.sum(axis=1, keepdims=True)).astype(np.float32)


def _frame(rng, depth_mm=True):
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 1.2]
    depth = (rng.integers(0, 5000, (48, 64)).astype(np.uint16) if depth_mm
             else rng.random((48, 64)).astype(np.float32) * 4)
    return proto.FrameMessage("job-1", 7, 12.5, rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), depth,
                       np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]), T)


def _d3_with_segmentation(rng, n_segments=5, floor=0.02, stride=2):
    """A 3D reply carrying its depth segmentation: a (24, 32) label image at stride 2."""
    labels = rng.integers(0, n_segments + 1, (24, 32)).astype(np.int32)
    kinds = rng.integers(1, 5, n_segments + 1).astype(np.int8)
    kinds[0] = 0
    return proto.Detections3D("job-1", 7, rng.random((1, 3)), rng.random((1, 3)), _probs(1, rng),
                              np.array([0.95], np.float32), np.array([40]), method="segments",
                              seg_labels=labels, seg_kinds=kinds, seg_floor=floor, seg_stride=stride)


def _messages(rng):
    masks = [rng.random((5, 7)) > 0.5, rng.random((3, 2)) > 0.5]
    d2 = proto.Detections2D("job-1", 7, 64, 48, [Detection2D((1, 2, 8, 7), masks[0], _probs(1, rng)[0], 0.9),
                                                  Detection2D((60, 40, 62, 43), masks[1], _probs(1, rng)[0], 0.3)],
                            model="instance2d", worker="w1", seconds=0.02)
    d3 = proto.Detections3D("job-1", 7, rng.random((3, 3)), rng.random((3, 3)), _probs(3, rng),
                            rng.random(3).astype(np.float32), np.array([10, 20, 30]), method="segments")
    fused = proto.FusedDetections("job-1", 7, 12.5, "fused+propsel", rng.random((2, 3)), rng.random((2, 3)),
                                  _probs(2, rng), np.array([0.5, 0.7], np.float32), ["2d", "both"],
                                  late=["detector3d"], timings={"fusion": 0.01})
    objs = [MapObject(4, rng.random(3), rng.random(3), _probs(1, rng)[0], 3, 0, 7)]
    return [
        _frame(rng), _frame(rng, depth_mm=False), d2, d3, fused,
        proto.MapUpdate("job-1", 7, objs, removed=[2]), proto.MapSnapshot("job-1", objs, frames=8, complete=True),
        proto.Control("job-1", "start", {"mode": "fused+propsel"}), proto.Control("job-1", "end-of-stream", frames=8),
        proto.ErrorReply("bad frame", "rgb"),
        _d3_with_segmentation(rng, 300),
        proto.MapSnapshot("job-1", objs, frames=8, complete=False, missing=np.array([3, 5], np.int64)),
        proto.Control("job-1", "end-of-stream", frames=8, skip=np.array([2], np.int64)),
        proto.SourceRequest("job-1", "office:2", "synthetic", seqs=np.array([1, 4], np.int64)),
        proto.FrameError("job-1", 7, "fusion", "zero-size array"),
        proto.Detections2D("job-1", 8, 64, 48, []), proto.Detections3D("job-1", 8, np.zeros((0, 3)), np.zeros((0, 3)),
                                                                       np.zeros((0, C), np.float32), np.zeros(0, np.float32),
                                                                       np.zeros(0, np.int64)),
        proto.Control("job-1", "end-of-stream", frames=8, token="a-bridge-token"),
        proto.Control("job-1", "start", {"mode": "3d"}, token_sha256="ab" * 32),
        proto.SourceRequest("job-1", "office:2", "synthetic", token="a-job-token"),
        dataclasses.replace(_frame(rng), token="a-job-token"),
        proto.FusedDetections("job-1", 9, 13.0, "fused+propsel", np.zeros((0, 3)), np.zeros((0, 3)),
                              np.zeros((0, C), np.float32), np.zeros(0, np.float32), [], skipped="keyframe"),
    ]


def _equal(a, b):
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(_equal(getattr(a, k), getattr(b, k)) for k in a.__dataclass_fields__)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    return a == b


def test_every_message_round_trips_exactly():
    rng = np.random.default_rng(0)
    for m in _messages(rng):
        back = type(m).decode(m.encode())
        assert _equal(m, back), type(m).__name__


def test_frames_carry_arrays_as_raw_bytes_not_lists():
    rng = np.random.default_rng(1)
    body = msgpack.unpackb(_frame(rng).encode(), raw=False)
    assert body["schema"] == proto.SCHEMA_VERSION and body["type"] == "frame"
    assert set(body["rgb"]) == {"dtype", "shape", "data"} and isinstance(body["rgb"]["data"], bytes)
    assert body["depth_unit"] == "mm" and body["depth"]["dtype"] == "<u2"


def test_detections2d_masks_are_cropped_bit_packed_and_restored_in_the_full_image():
    rng = np.random.default_rng(3)
    d2 = _messages(rng)[2]
    body = msgpack.unpackb(d2.encode(), raw=False)
    assert len(body["instances"][0]["mask"]["bits"]) == (5 * 7 + 7) // 8
    full = proto.Detections2D.decode(d2.encode()).full_masks()
    assert full.shape == (2, 48, 64)
    assert np.array_equal(full[0, 2:7, 1:8], d2.instances[0].mask) and full[0].sum() == d2.instances[0].mask.sum()


def _tamper(msg, **changes):
    body = msgpack.unpackb(msg.encode(), raw=False)
    for k, v in changes.items():
        path = k.split("__")
        target = body
        for p in path[:-1]:
            target = target[int(p)] if p.isdigit() else target[p]
        if v is ...:
            del target[path[-1]]
        else:
            target[path[-1]] = v
    return msgpack.packb(body, use_bin_type=True)


@pytest.mark.parametrize("make, changes, field, words", [
    (lambda r: _frame(r), {"schema": 99}, "schema", "unsupported schema version 99"),
    (lambda r: _frame(r), {"type": "fused"}, "type", "expected a 'frame' message"),
    (lambda r: _frame(r), {"seq": -1}, "seq", "outside"),
    (lambda r: _frame(r), {"seq": ...}, "seq", "missing"),
    (lambda r: _frame(r), {"job": "a/b"}, "job", "job id must be"),
    (lambda r: _frame(r), {"job": "**"}, "job", "job id must be"),
    (lambda r: _frame(r), {"rgb__shape": [48, 64, 4]}, "rgb", "do not fill shape"),
    (lambda r: _frame(r), {"rgb__dtype": "<f4"}, "rgb", "not allowed here"),
    (lambda r: _frame(r), {"depth_unit": "m"}, "depth", "not allowed here"),
    (lambda r: _frame(r), {"depth_unit": "cm"}, "depth_unit", "is not one of"),
    (lambda r: _frame(r), {"K__data": np.zeros((3, 3)).tobytes()}, "K", "fx, fy > 0"),
    (lambda r: _frame(r), {"T_map_cam__data": np.diag([2.0, 2.0, 2.0, 1.0]).tobytes()}, "T_map_cam", "not rigid"),
    (lambda r: _frame(r), {"stamp": float("nan")}, "stamp", "finite"),
    (lambda r: _frame(r), {"class_list": "coco/2017"}, "class_list", "class list id must be"),
    (lambda r: _messages(r)[2], {"instances__0__box": [5, 2, 3, 7]}, "instances[0].box", "x0 < x1"),
    (lambda r: _messages(r)[2], {"instances__0__box": [1, 2, 80, 7]}, "instances[0].box", "x0 < x1"),
    (lambda r: _messages(r)[2], {"instances__1__mask__bits": b"\x00" * 9}, "instances[1].mask.bits", "packed bits"),
    (lambda r: _messages(r)[2], {"instances__0__probs__data": np.full(C, 0.5, np.float32).tobytes()},
     "instances[0].probs", "must sum to 1"),
    (lambda r: _messages(r)[2], {"instances__0__probs__data": np.full(C, 2.0, np.float32).tobytes()},
     "instances[0].probs", "values above"),
    (lambda r: _messages(r)[2], {"instances__1__probs__shape": [C - 1],                 # one class count a message
                                 "instances__1__probs__data": np.full(C - 1, 1 / (C - 1), np.float32).tobytes()},
     "instances[1].probs", f"does not match ({C})"),
    (lambda r: _messages(r)[2], {"instances__0__score": 1.5}, "instances[0].score", "outside"),
    (lambda r: _messages(r)[3], {"extents__shape": [2, 3]}, "extents", "do not fill shape"),
    (lambda r: _messages(r)[3], {"support__dtype": "<f8"}, "support", "not allowed here"),
    (lambda r: _messages(r)[4], {"provenance": ["2d"]}, "provenance", "must be 2 entries"),
    (lambda r: _messages(r)[5], {"last_seq__data": np.array([-1], np.int64).tobytes()}, "last_seq", "below"),
    (lambda r: _messages(r)[7], {"action": "explode"}, "action", "is not one of"),
    (lambda r: _frame(r), {"rgb__shape": [4294967296, 4294967296, 3]}, "rgb", "do not fill shape"),   # wraps in numpy
    (lambda r: _messages(r)[11], {"missing__data": np.array([-2, 3], np.int64).tobytes()}, "missing", "below"),
    (lambda r: _messages(r)[12], {"skip__dtype": "<f8"}, "skip", "not allowed here"),
    (lambda r: _messages(r)[13], {"seqs__shape": [1, 2]}, "seqs", "does not match"),
    (lambda r: _messages(r)[14], {"seq": -3}, "seq", "outside"),
])
def test_malformed_messages_are_rejected_naming_the_field(make, changes, field, words):
    msg = make(np.random.default_rng(4))
    with pytest.raises(ProtoError) as e:
        type(msg).decode(_tamper(msg, **changes))
    assert e.value.field == field and words in str(e.value)


@pytest.mark.parametrize("payload", [b"", b"\xc1garbage", b"\x93\x01\x02\x03", msgpack.packb({"type": "frame"}), "text"])
def test_garbage_payloads_are_rejected(payload):
    with pytest.raises(ProtoError):
        proto.FrameMessage.decode(payload)


def test_key_expressions_and_their_parsers():
    assert keys.frames("j1") == "fusemap/jobs/j1/frames"
    assert keys.worker_infer("detector2d", "w-3") == "fusemap/workers/detector2d/w-3/infer"
    assert keys.parse_worker("fusemap/workers/detector3d/abc") == ("detector3d", "abc")
    assert keys.parse_job(keys.map_updates("j.2")) == "j.2"
    assert keys.parse_alive(keys.alive("mapper", "m1")) == ("mapper", "m1")
    for bad in ("", "a/b", "*", "a b", "$x", "-x"):
        with pytest.raises(ValueError):
            keys.frames(bad)
    with pytest.raises(ValueError):
        keys.worker("detector9", "w")


def test_detections3d_segmentation_travels_in_its_smallest_dtype_compressed():
    rng = np.random.default_rng(3)
    for n, dtype in ((5, "|u1"), (255, "|u1"), (256, "<u2"), (70000, "<i4")):
        m = _d3_with_segmentation(rng, n, floor=None)
        seg = msgpack.unpackb(m.encode(), raw=False)["segmentation"]
        assert seg["labels"]["dtype"] == dtype and isinstance(seg["labels"]["zlib"], bytes)
        assert "floor_height" not in seg and seg["stride"] == 2
        back = proto.Detections3D.decode(m.encode())
        assert back.seg_labels.dtype == np.int32 and np.array_equal(back.seg_labels, m.seg_labels)
        assert back.seg_floor is None and np.array_equal(back.seg_kinds, m.seg_kinds)
    old = proto.Detections3D.decode(_messages(rng)[3].encode())        # a reply without one still decodes
    assert old.seg_labels is None and old.seg_kinds is None and old.seg_stride == 1
    with pytest.raises(ValueError, match="labels"):
        proto.Detections3D("j", 0, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, C), np.float32),
                           np.zeros(0, np.float32), np.zeros(0, np.int64), seg_labels=np.full((2, 2), 3),
                           seg_kinds=np.zeros(2, np.int8)).encode()


def _labels_map(a, dtype="|u1"):
    return {"shape": list(a.shape), "dtype": dtype, "zlib": zlib.compress(np.ascontiguousarray(a, dtype).tobytes())}


_LAB = np.ones((24, 32), np.uint8)


@pytest.mark.parametrize("change, field, words", [
    ({"segmentation": [1, 2]}, "segmentation", "map"),
    ({"labels": None}, "segmentation.labels", "missing"),
    ({"labels": {"shape": [24, 32], "dtype": "|u1"}}, "segmentation.labels.zlib", "missing"),
    ({"labels": {**_labels_map(_LAB), "shape": [24, 33]}}, "segmentation.labels.zlib", "exactly 792 bytes"),
    ({"labels": {**_labels_map(_LAB), "shape": [0, 32]}}, "segmentation.labels.shape", "[height, width]"),
    ({"labels": {**_labels_map(_LAB), "shape": [24]}}, "segmentation.labels.shape", "[height, width]"),
    ({"labels": {**_labels_map(_LAB), "dtype": "<f4"}}, "segmentation.labels.dtype", "not one of"),
    ({"labels": {**_labels_map(_LAB), "zlib": b"not zlib"}}, "segmentation.labels.zlib", "not zlib"),
    ({"labels": {**_labels_map(_LAB), "zlib": "text"}}, "segmentation.labels.zlib", "bytes"),
    ({"labels": _labels_map(np.ones((48, 64), np.uint8)) | {"shape": [24, 32]}}, "segmentation.labels.zlib",
     "exactly"),                                                         # inflates past the image: refused
    ({"labels": _labels_map(np.full((24, 32), 9, np.uint8))}, "segmentation.labels", "0..5"),
    ({"labels": _labels_map(np.full((24, 32), -1, np.int32), "<i4")}, "segmentation.labels", "0..5"),
    ({"kinds": np.zeros(6, np.int32)}, "segmentation.kinds", "int8"),
    ({"kinds": np.array([0, 1, -2], np.int8)}, "segmentation.kinds", "below"),
    ({"kinds": np.array([1, 1, 1, 1, 1, 1], np.int8)}, "segmentation.kinds", "kind 0"),
    ({"kinds": np.zeros(0, np.int8)}, "segmentation.kinds", "kind 0"),
    ({"kinds": np.zeros((2, 3), np.int8)}, "segmentation.kinds", "shape"),
    ({"stride": 0}, "segmentation.stride", "outside"),
    ({"stride": 65}, "segmentation.stride", "outside"),
    ({"stride": "2"}, "segmentation.stride", "integer"),
    ({"stride": None}, "segmentation.stride", "missing"),
    ({"floor_height": float("nan")}, "segmentation.floor_height", "finite"),
    ({"floor_height": "low"}, "segmentation.floor_height", "number"),
])
def test_a_bad_detections3d_segmentation_is_rejected_naming_the_field(change, field, words):
    from proto.codec import decode, encode

    body = decode(_d3_with_segmentation(np.random.default_rng(4)).encode(), "detections3d").body
    if "segmentation" in change:
        body["segmentation"] = change["segmentation"]
    else:
        for k, v in change.items():
            if v is None:
                body["segmentation"].pop(k)
            else:
                body["segmentation"][k] = v
    with pytest.raises(ProtoError, match=words) as err:
        proto.Detections3D.decode(encode(body))
    assert err.value.field == field


def test_a_skipped_fused_message_names_a_known_reason_and_carries_no_detections():
    rng = np.random.default_rng(3)
    empty = proto.FusedDetections("job-1", 9, 13.0, "3d", np.zeros((0, 3)), np.zeros((0, 3)),
                                  np.zeros((0, C), np.float32), np.zeros(0, np.float32), [], skipped="lag")
    assert proto.FusedProgress.decode(empty.encode()).skipped == "lag"
    assert proto.FusedProgress.decode(_messages(rng)[4].encode()).skipped is None
    with pytest.raises(ProtoError, match=r"skipped: 'tired' is not one of \['keyframe', 'lag'\]"):
        proto.FusedDetections.decode(dataclasses.replace(empty, skipped="tired").encode())
    full = dataclasses.replace(_messages(rng)[4], skipped="keyframe")
    with pytest.raises(ProtoError, match="skipped: a skipped frame carries no detections, this one 2"):
        proto.FusedDetections.decode(full.encode())

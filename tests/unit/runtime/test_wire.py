"""The vocabulary through the wire and back: frames (depth in millimetres), 2D instances, cuboids, maps."""

from __future__ import annotations

import numpy as np
import pytest

from fusemap.runtime import wire
from fusemap.runtime.wire_segmentation import segmentation_from_message
from fusemap.types import CLASS_IDS, CLASS_LIST, Cuboids, Frame, GeometryError, Instances2D, MapObjects
from proto import (Detection2D, Detections2D, Detections3D, FrameMessage, FusedDetections, MapObject, MapSnapshot,
                   ProtoError)

C = len(CLASS_LIST)


def test_frame_round_trip_converts_depth_once():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 5, (24, 32)).astype(np.float32)
    depth[0, 0] = np.nan
    frame = Frame(4, 1.5, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), depth, np.array(
        [[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]), np.eye(4))
    msg = FrameMessage.decode(wire.frame_message("j1", frame).encode())
    assert msg.depth.dtype == np.uint16 and msg.depth[0, 0] == 0
    back = wire.frame_from_message(msg)
    assert back.depth.dtype == np.float32 and back.depth[0, 0] == 0
    assert np.abs(back.depth[1:] - depth[1:]).max() <= 0.0005 + 1e-6
    assert back.seq == 4 and np.array_equal(back.rgb, frame.rgb)


def test_float_depth_frames_read_nan_and_negative_as_no_return():
    d = np.array([[np.nan, -1.0], [2.0, 0.5]], np.float32)
    msg = FrameMessage("j", 0, 0.0, np.zeros((2, 2, 3), np.uint8), d, np.eye(3), np.eye(4))
    assert wire.frame_from_message(msg).depth.tolist() == [[0.0, 0.0], [2.0, 0.5]]


def test_instances_round_trip_with_full_masks():
    masks = np.zeros((2, 20, 30), bool)
    masks[0, 2:5, 3:9] = True
    masks[1, 10:20, 0:4] = True
    probs = np.full((2, C), 1.0 / C, np.float32)
    inst = Instances2D(np.array([[3, 2, 9, 5], [0, 10, 4, 20]], np.float32), masks, probs, np.array([0.9, 0.4], np.float32))
    back = wire.instances_from_message(Detections2D.decode(wire.instances_message("j", 3, inst).encode()))
    assert np.array_equal(back.masks, masks) and np.allclose(back.probs, probs) and back.scores.tolist() == [
        np.float32(0.9), np.float32(0.4)]


def test_cuboids_and_maps_round_trip():
    probs = np.full((2, C), 0.01, np.float32)
    probs[:, CLASS_IDS["chair"]] = 1 - 0.01 * (C - 1)
    cub = Cuboids([[0, 0, 1], [2, 2, 1]], np.ones((2, 3)), probs, [0.8, 0.6], ["both", "2d"], [100, 50])
    fused = wire.cuboids_from_message(FusedDetections.decode(wire.fused_message("j", 1, 0.0, "fused", cub).encode()))
    assert fused.provenance.tolist() == ["both", "2d"] and np.allclose(fused.centroids, cub.centroids)
    props = wire.cuboids_from_message(Detections3D.decode(wire.proposals_message("j", 1, cub, "segments").encode()))
    assert props.provenance.tolist() == ["3d", "3d"] and props.support.tolist() == [100, 50]
    objs = MapObjects(cub.centroids, cub.extents, cub.probs, [1, 1], ids=[4, 9], observations=[2, 5], first_seq=[0, 1],
                      last_seq=[3, 7])
    snap = MapSnapshot.decode(MapSnapshot("j", wire.map_object_list(objs), 8, True).encode())
    back = wire.map_objects(snap)
    assert back.ids.tolist() == [4, 9] and back.observations.tolist() == [2, 5] and back.label_names == ["chair", "chair"]


def test_point_sets_and_the_frame_view_travel_with_the_detections():
    import pytest

    from proto import ProtoError
    from proto.codec import decode, encode

    probs = np.full((3, len(CLASS_LIST)), 1.0 / len(CLASS_LIST), np.float32)
    points = [np.array([[0, 0, 0], [0.02, 0, 0]], np.float32), None, np.zeros((5, 3), np.float32) + 1]
    fused = Cuboids(np.zeros((3, 3)), np.ones((3, 3)), probs, np.full(3, 0.8, np.float32), ["2d", "3d", "both"],
                    points=points)
    frame = Frame(7, 0.5, np.zeros((48, 64, 3), np.uint8), np.full((48, 64), 2.0, np.float32),
                  np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]), np.eye(4))
    view = frame.view(4)
    assert view.depth.shape == (12, 16)
    msg = FusedDetections.decode(wire.fused_message("j", 7, 0.5, "fused", fused, pose=frame.T_map_cam, view=view).encode())
    back = wire.cuboids_from_message(msg)
    assert back.points[1] is None and np.array_equal(back.points[0], points[0]) and len(back.points[2]) == 5
    again = wire.view_from_message(msg)
    assert np.allclose(again.depth, 2.0) and np.allclose(again.camera.K, view.camera.K)
    props = Detections3D.decode(wire.proposals_message("j", 7, fused).encode())
    assert [None if p is None else len(p) for p in props.points] == [2, None, 5]
    # the counts must cover the points exactly, and be one per detection
    body = decode(msg.encode(), "fused").body
    body["point_counts"] = np.array([2, 0, 4], np.int32)
    with pytest.raises(ProtoError, match="points"):
        FusedDetections.decode(encode(body))
    body["point_counts"] = np.array([2, 5], np.int32)
    with pytest.raises(ProtoError, match="point_counts"):
        FusedDetections.decode(encode(body))



def test_the_3d_branchs_segmentation_travels_with_its_proposals_and_is_rebuilt_on_the_frame():
    """A rendered frame through the wire: the 3D branch's segmentation (full frame at 320x240,
    every 2nd pixel at 640x480) rebuilt by the fusion from the reply and the frame equals it;
    a reply without one gives None, and labels that cannot be the frame's are refused."""
    import pytest

    from fusemap.models.registry import load_3d
    from fusemap.ops.geometry import GeometryError
    from fusemap.sim.world import World

    branch = load_3d()
    world = World.build("office:5", 0, "day")
    for (w, h), stride in (((320, 240), 1), ((640, 480), 2)):
        (frame,) = world.frames(1, w, h)
        frame = wire.frame_from_message(FrameMessage.decode(wire.frame_message("j", frame).encode()))
        props, seg = branch.detect(frame.depth, frame.K, frame.T_map_cam)
        assert seg.stride == stride and seg.labels.shape == (h // stride, w // stride) and seg.n_segments > 3
        msg = Detections3D.decode(wire.proposals_message("j", frame.seq, props, "segments", segmentation=seg).encode())
        back = segmentation_from_message(msg, frame)
        assert back.stride == stride and back.floor_height == seg.floor_height
        for name in ("labels", "kinds", "points_cam", "valid", "up", "T_map_cam"):
            assert np.array_equal(getattr(back, name), getattr(seg, name)), name
        assert np.array_equal(wire.cuboids_from_message(msg).centroids, props.centroids)
        plain = Detections3D.decode(wire.proposals_message("j", frame.seq, props, "segments").encode())
        assert plain.seg_labels is None and segmentation_from_message(plain, frame) is None
        msg.seg_stride = 3 - stride                                  # another grid: refused
        with pytest.raises(GeometryError, match="work grid"):
            segmentation_from_message(msg, frame)


def test_map_rows_travel_as_arrays_and_read_as_map_objects():
    from proto import MapUpdate
    from proto.messages import MapObject, MapObjectRows

    probs = np.full((3, C), 1.0 / C, np.float32)
    objs = MapObjects(np.arange(9.0).reshape(3, 3), np.ones((3, 3)), probs, np.ones(3), ids=[2, 5, 9],
                      observations=[1, 2, 3], first_seq=[0, 1, 2], last_seq=[4, 5, 6])
    provenance = {2: {"sightings": [[0, "2d"], [4, None]], "branch_counts": {"2d": 1}}, 9: {"sightings": [[2, "both"]],
                                                                                          "branch_counts": {"both": 3}}}
    rows = wire.map_object_list(objs, provenance)
    assert isinstance(rows, MapObjectRows) and len(rows) == 3
    by_hand = [MapObject(int(objs.ids[i]), objs.centroids[i], objs.extents[i], probs[i], int(objs.observations[i]),
                         int(objs.first_seq[i]), int(objs.last_seq[i])) for i in range(3)]
    code = {"2d": 0, "3d": 1, "both": 2}
    for o in by_hand:                                      # what the per-object converter made
        p = provenance.get(o.id, {"sightings": [], "branch_counts": {}})
        o.sightings = np.array([[q, code.get(b, -1)] for q, b in p["sightings"]], np.int64).reshape(-1, 2)
        o.branch_counts = np.array([p["branch_counts"].get(b, 0) for b in ("2d", "3d", "both")], np.int64)
    assert MapSnapshot("j", rows, 7, False).encode() == MapSnapshot("j", by_hand, 7, False).encode()
    assert MapUpdate("j", 3, rows, [4]).encode() == MapUpdate("j", 3, by_hand, [4]).encode()
    plain = wire.map_object_list(objs)
    assert MapSnapshot("j", plain, 7, False).encode() == MapSnapshot("j", [MapObject(
        o.id, o.centroid, o.extent, o.probs, o.observations, o.first_seq, o.last_seq) for o in by_hand], 7, False).encode()

    back = MapSnapshot.decode(MapSnapshot("j", rows, 7, False).encode())
    assert isinstance(back.objects, MapObjectRows) and not back.objects.materialised
    m = wire.map_objects(back)
    assert m.ids.tolist() == [2, 5, 9] and np.array_equal(m.centroids, objs.centroids) and m.centroids.flags.writeable
    assert [wire.provenance_of(o)["sightings"] for o in back.objects] == [
        [{"seq": 0, "branch": "2d"}, {"seq": 4, "branch": None}], [], [{"seq": 2, "branch": "both"}]]
    assert back.objects.materialised and back.objects[1].id == 5 and [o.id for o in back.objects[1:]] == [5, 9]
    back.objects[0].observations = 8                       # once read as objects, the objects are what travels
    again = MapSnapshot.decode(MapSnapshot("j", back.objects, 7, False).encode())
    assert [o.observations for o in again.objects] == [8, 2, 3]
    assert wire.map_objects(again).observations.tolist() == [8, 2, 3]
    empty = MapSnapshot.decode(MapSnapshot("j", wire.map_object_list(objs[[]]), 0, False).encode())
    assert len(empty.objects) == 0 and len(wire.map_objects(empty)) == 0


def _uniform(n, classes=C):
    return np.full((n, classes), 1.0 / classes, np.float32)


def _fused(provenance=("2d", "both"), probs=None, class_list="benchbot"):
    n = len(provenance)
    return FusedDetections("j", 3, 0.0, "fused", np.zeros((n, 3)), np.ones((n, 3)),
                           _uniform(n) if probs is None else probs, np.full(n, 0.5, np.float32), list(provenance),
                           class_list=class_list)


@pytest.mark.parametrize("message, convert, field, words", [
    (_fused(class_list="coco"), wire.cuboids_from_message, "class_list", "'coco' is not one of ['benchbot']"),
    (_fused(("2d", "laser")), wire.cuboids_from_message, "provenance", "must be 2 entries of ('2d', '3d', 'both')"),
    (_fused(probs=_uniform(2, C - 1)), wire.cuboids_from_message, "probs",
     f"over {C - 1} classes, but class list 'benchbot' has {C}"),
    (Detections3D("j", 3, np.zeros((1, 3)), np.ones((1, 3)), _uniform(1, 5), np.ones(1, np.float32), np.ones(1)),
     wire.cuboids_from_message, "probs", f"over 5 classes, but class list 'benchbot' has {C}"),
    (Detections2D("j", 3, 8, 8, [Detection2D((0, 0, 2, 2), np.ones((2, 2), bool), _uniform(1, 4)[0], 0.5)]),
     wire.instances_from_message, "instances[0].probs", f"over 4 classes, but class list 'benchbot' has {C}"),
    (MapSnapshot("j", [MapObject(1, np.zeros(3), np.ones(3), _uniform(1)[0], 1, 0, 0)], class_list="coco"),
     wire.map_objects, "class_list", "'coco' is not one of ['benchbot']"),
    (MapSnapshot("j", [MapObject(1, np.zeros(3), np.ones(3), _uniform(1, 3)[0], 1, 0, 0)]),
     wire.map_objects, "probs", f"over 3 classes, but class list 'benchbot' has {C}"),
])
def test_what_a_message_means_is_checked_where_it_is_converted(message, convert, field, words):
    """The wire contract checks a message's form; the class list its id names, the number of
    classes that list has and the provenance names are the vocabulary's, and the converter
    refuses a message against them as a decoder would: ProtoError naming the field."""
    decoded = type(message).decode(message.encode())           # well-formed: the wire takes it
    with pytest.raises(ProtoError) as e:
        convert(decoded)
    assert e.value.field == field and words in str(e.value)


def test_a_map_objects_branch_counts_are_over_the_vocabularys_branches():
    obj = MapObject(1, np.zeros(3), np.ones(3), _uniform(1)[0], 2, 0, 1,
                    sightings=np.array([[0, 1], [1, 0]], np.int64), branch_counts=np.array([1, 1], np.int64))
    back = MapSnapshot.decode(MapSnapshot("j", [obj]).encode())      # two branches counted: well-formed
    assert back.objects[0].branch_counts.tolist() == [1, 1]
    with pytest.raises(ProtoError, match="branch_counts: must count the 3 branches"):
        wire.provenance_of(back.objects[0])
    obj.branch_counts = np.array([1, 1, 0], np.int64)
    assert wire.provenance_of(MapSnapshot.decode(MapSnapshot("j", [obj]).encode()).objects[0]) == {
        "frames": [0, 1], "sightings": [{"seq": 0, "branch": "3d"}, {"seq": 1, "branch": "2d"}],
        "branch_counts": {"2d": 1, "3d": 1, "both": 0}}


def test_segment_kinds_are_checked_by_the_segmentation_the_reply_rebuilds():
    depth = np.ones((8, 8), np.float32)
    frame = Frame(0, 0.0, np.zeros((8, 8, 3), np.uint8), depth, np.array([[8.0, 0, 4], [0, 8.0, 4], [0, 0, 1]]),
                  np.eye(4))
    labels = np.zeros((8, 8), np.int32)
    labels[2:4, 2:4], labels[5:7, 5:7] = 1, 2
    reply = Detections3D("j", 0, np.zeros((0, 3)), np.zeros((0, 3)), _uniform(0), np.zeros(0, np.float32),
                         np.zeros(0, np.int64), seg_labels=labels, seg_kinds=np.array([0, 1, 7], np.int8))
    msg = Detections3D.decode(reply.encode())                        # kind 7: the wire does not know kinds
    with pytest.raises(GeometryError, match="kinds must be a vector starting with 0 of values in 0..4"):
        segmentation_from_message(msg, frame)
    msg.seg_kinds = np.array([0, 1, 4], np.int8)
    assert segmentation_from_message(msg, frame).kinds.tolist() == [0, 1, 4]

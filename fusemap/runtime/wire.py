"""Converters between the vocabulary (:mod:`fusemap.types`) and the wire messages (:mod:`proto`).

The one place a message becomes a Frame, Instances2D, Cuboids or MapObjects and back, so the
services and the API use the vocabulary and only this module knows both sides. Depth travels as
uint16 millimetres and is metres in memory.

The wire contract checks a message's form (``proto``: fields, dtypes, shapes, ranges, one class
count throughout a message); what the values mean is the vocabulary's, and this module checks it
as it converts: the class list a message's ``class_list`` id names (:data:`fusemap.types.CLASS_LISTS`)
and its number of classes, the provenance names (:data:`fusemap.types.PROVENANCE`). A message that
fails raises :class:`proto.ProtoError` naming the field, as a decoder would.
"""

from __future__ import annotations

import numpy as np

from fusemap.types import CLASS_LISTS, PROVENANCE, Camera, Cuboids, DepthView, Frame, Instances2D, MapObjects
from fusemap.types.units import depth_to_m, depth_to_units
from proto import (
    Control, Detection2D, Detections2D, Detections3D, ErrorReply, FrameMessage, FusedDetections, MapObject,
    MapSnapshot, MapUpdate, ProtoError,
)
from proto.messages import BRIDGE_ACTIONS, COORDINATOR_ACTIONS
from proto import keys
from proto.messages import MapObjectRows


# -- what a message's values mean ------------------------------------------------------------------
def class_list_of(msg) -> tuple[str, ...]:
    """The class list a message's ``class_list`` id names; ProtoError when the vocabulary has none
    of that id."""
    try:
        return CLASS_LISTS[msg.class_list]
    except KeyError:
        raise ProtoError("class_list", f"{msg.class_list!r} is not one of {sorted(CLASS_LISTS)}") from None


def _over(class_list: tuple[str, ...], msg, field: str, probs) -> None:
    """ProtoError naming ``field`` unless its probability rows are over ``class_list``'s classes."""
    p = np.asarray(probs)
    if p.size and p.shape[-1] != len(class_list):
        raise ProtoError(field, f"probability vectors over {p.shape[-1]} classes, but class list "
                                f"{msg.class_list!r} has {len(class_list)}")


# -- frames ---------------------------------------------------------------------------------------
def frame_message(job: str, frame: Frame, token: str = "") -> FrameMessage:
    """A frame as it travels: depth in uint16 millimetres; ``token`` the job's (fusion checks it)."""
    return FrameMessage(job, frame.seq, frame.stamp, frame.rgb, frame.depth_mm(), frame.K, frame.T_map_cam,
                        token=token)


def frame_from_message(msg: FrameMessage) -> Frame:
    """The frame a message carries, depth in float32 metres (a float depth is cleaned of NaN
    and negative values, which read as no return)."""
    if msg.depth.dtype == np.uint16:
        depth = depth_to_m(msg.depth)
    else:
        depth = msg.depth.astype(np.float32, copy=True)
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return Frame(msg.seq, msg.stamp, msg.rgb, depth, msg.K, msg.T_map_cam)


# -- the 2D branch --------------------------------------------------------------------------------
def instances_message(job: str, seq: int, inst: Instances2D, worker: str = "") -> Detections2D:
    """The 2D branch's instances as a message: each full-image mask cropped to its box."""
    height, width = inst.masks.shape[1:] if inst.masks.ndim == 3 else (0, 0)
    dets = []
    for box, mask, p, s in zip(inst.boxes, inst.masks, inst.probs, inst.scores):
        x0, y0 = int(np.floor(box[0])), int(np.floor(box[1]))
        x1, y1 = int(np.ceil(box[2])), int(np.ceil(box[3]))
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(max(x1, x0 + 1), width), min(max(y1, y0 + 1), height)
        dets.append(Detection2D((x0, y0, x1, y1), mask[y0:y1, x0:x1], p, float(s)))
    return Detections2D(job, seq, width, height, dets, inst.model, worker, inst.seconds)


def instances_from_message(msg: Detections2D) -> Instances2D:
    """The instances a message carries, with full-image masks."""
    class_list = class_list_of(msg)
    n = len(msg.instances)
    if n:
        _over(class_list, msg, "instances[0].probs", msg.instances[0].probs)   # one width: the decoder's check
    boxes = np.array([d.box for d in msg.instances], np.float32).reshape(n, 4)
    probs = np.array([d.probs for d in msg.instances], np.float32).reshape(n, len(class_list))
    scores = np.array([d.score for d in msg.instances], np.float32)
    return Instances2D(boxes, msg.full_masks(), probs, scores, class_list, msg.model, msg.seconds)


# -- cuboids: 3D proposals and fused detections ---------------------------------------------------
def proposals_message(job: str, seq: int, props: Cuboids, method: str = "", worker: str = "",
                      seconds: float = 0.0, segmentation=None) -> Detections3D:
    """The 3D branch's proposals as a message; ``segmentation`` (the
    :class:`fusemap.perception.depthseg.DepthSegmentation` they came from) travels with them as
    its labels, kinds, floor height and stride, so the fusion can rebuild it
    (:func:`fusemap.runtime.wire_segmentation.segmentation_from_message`) instead of segmenting
    the frame again."""
    msg = Detections3D(job, seq, props.centroids, props.extents, props.probs, props.scores, props.support,
                       method, worker, seconds, points=_point_list(props))
    if segmentation is not None:
        msg.seg_labels, msg.seg_kinds = segmentation.labels, segmentation.kinds
        msg.seg_floor, msg.seg_stride = segmentation.floor_height, segmentation.stride
    return msg


def _point_list(cuboids: Cuboids) -> list | None:
    """The cuboids' point sets for the wire, None when no cuboid has any."""
    if not any(p is not None for p in cuboids.points):
        return None
    return list(cuboids.points)


def fused_message(job: str, seq: int, stamp: float, mode: str, fused: Cuboids, late=(), timings=None,
                  pose=None, view: DepthView | None = None) -> FusedDetections:
    """A frame's fused detections as a message; ``pose`` (the frame's T_map_cam) travels with them
    when given, so the mapper can keep the camera trajectory, and ``view`` (the frame's
    subsampled depth) so it can count the objects the frame saw and did not detect."""
    return FusedDetections(job, seq, stamp, mode, fused.centroids, fused.extents, fused.probs, fused.scores,
                           [str(p) for p in fused.provenance], list(late), dict(timings or {}),
                           T_map_cam=None if pose is None else np.asarray(pose, np.float64),
                           points=_point_list(fused),
                           view_depth=None if view is None else depth_to_units(view.depth),
                           view_K=None if view is None else view.camera.K)


def skipped_message(job: str, seq: int, stamp: float, mode: str, reason: str, timings=None) -> FusedDetections:
    """The fused message of a frame fusion skipped (``reason``: one of ``proto.SKIP_REASONS``):
    no detections, so the source's window and the job's counts move on, and the mapper, which
    integrates nothing of it, does not wait for it."""
    return FusedDetections(job, seq, stamp, mode, np.zeros((0, 3)), np.zeros((0, 3)),
                           np.zeros((0, len(CLASS_LISTS["benchbot"])), np.float32), np.zeros(0, np.float32), [],
                           timings=dict(timings or {}), skipped=reason)


def view_from_message(msg: FusedDetections) -> DepthView | None:
    """The frame's subsampled depth and camera a fused message carries (None without them or a pose)."""
    if msg.view_depth is None or msg.T_map_cam is None:
        return None
    return DepthView(depth_to_m(msg.view_depth), Camera(msg.view_K, msg.T_map_cam))


def cuboids_from_message(msg: Detections3D | FusedDetections) -> Cuboids:
    """The cuboids of a 3D branch's reply (provenance ``3d``) or of a fused frame."""
    class_list = class_list_of(msg)
    _over(class_list, msg, "probs", msg.probs)
    provenance = getattr(msg, "provenance", None)
    if provenance is None:
        provenance = ["3d"] * len(msg.scores)
    elif any(p not in PROVENANCE for p in provenance):
        raise ProtoError("provenance", f"must be {len(msg.scores)} entries of {PROVENANCE}")
    return Cuboids(msg.centroids, msg.extents, msg.probs, msg.scores, np.array(provenance, "<U4").reshape(-1),
                   getattr(msg, "support", None), class_list, getattr(msg, "points", None))


# -- maps -----------------------------------------------------------------------------------------
def map_object_list(objs: MapObjects, provenance: dict | None = None) -> MapObjectRows:
    """Map objects as messages (:class:`proto.messages.MapObjectRows`: the arrays as they travel,
    read as a list of MapObject); ``provenance`` (``ObjectMap.provenance()``: id -> sightings and
    branch counts) adds where each came from."""
    n = len(objs)
    rows = MapObjectRows(np.asarray(objs.ids, np.int64), objs.centroids, objs.extents, objs.probs.astype(np.float32),
                         np.asarray(objs.observations, np.int64), np.asarray(objs.first_seq, np.int64),
                         np.asarray(objs.last_seq, np.int64))
    if provenance is not None:
        code = {b: k for k, b in enumerate(PROVENANCE)}
        empty = {"sightings": [], "branch_counts": {}}
        found = [provenance.get(i, empty) for i in rows.ids.tolist()]
        counts = np.array([len(p["sightings"]) for p in found], np.int64)
        flat = [(int(q), code.get(b, -1)) for p in found for q, b in p["sightings"]]
        rows.sighting_counts = counts
        rows.sightings = np.array(flat, np.int64).reshape(-1, 2)
        rows.branch_counts = np.array([[int(p["branch_counts"].get(b, 0)) for b in PROVENANCE] for p in found],
                                      np.int64).reshape(n, len(PROVENANCE))
    return rows


def provenance_of(obj: MapObject) -> dict | None:
    """Where a map object came from, as JSON-ready builtins (None when the message had no
    provenance): ``frames`` (the distinct seqs of its latest observations), ``sightings``
    ([{seq, branch}] per observation: a frame can hold two that were merged; branch ``2d``, ``3d``,
    ``both`` or None) and ``branch_counts``."""
    if obj.sightings is None and obj.branch_counts is None:
        return None
    if obj.branch_counts is not None and len(obj.branch_counts) != len(PROVENANCE):
        raise ProtoError("branch_counts", f"must count the {len(PROVENANCE)} branches {PROVENANCE}, "
                                          f"got {len(obj.branch_counts)}")
    rows = np.zeros((0, 2), np.int64) if obj.sightings is None else np.asarray(obj.sightings).reshape(-1, 2)
    counts = np.zeros(len(PROVENANCE), np.int64) if obj.branch_counts is None else obj.branch_counts
    return {"frames": sorted({int(q) for q, _ in rows}),
            "sightings": [{"seq": int(q), "branch": PROVENANCE[b] if b >= 0 else None} for q, b in rows],
            "branch_counts": {b: int(n) for b, n in zip(PROVENANCE, counts)}}


def map_objects(msg: MapSnapshot | MapUpdate) -> MapObjects:
    """The map objects of a snapshot (the whole map) or an update (the objects that changed)."""
    items = msg.objects if isinstance(msg, MapSnapshot) else msg.changed
    class_list = class_list_of(msg)
    n = len(items)
    if isinstance(items, MapObjectRows) and not items.materialised:     # its arrays, copied (writable)
        _over(class_list, msg, "probs", items.probs)
        return MapObjects(np.array(items.centroids, np.float64).reshape(n, 3),
                          np.array(items.extents, np.float64).reshape(n, 3),
                          np.array(items.probs, np.float32).reshape(n, len(class_list)), np.ones(n, np.float32),
                          None, None, class_list, ids=np.array(items.ids, np.int64),
                          observations=np.array(items.observations, np.int64),
                          first_seq=np.array(items.first_seq, np.int64), last_seq=np.array(items.last_seq, np.int64))
    col = lambda name, dtype, width=None: np.array([getattr(o, name) for o in items], dtype).reshape(  # noqa: E731
        (n,) if width is None else (n, width))
    probs = (np.array([o.probs for o in items], np.float32).reshape(n, -1) if n
             else np.zeros((0, len(class_list)), np.float32))
    _over(class_list, msg, "probs", probs)
    return MapObjects(col("centroid", np.float64, 3), col("extent", np.float64, 3),
                      probs, np.ones(n, np.float32), None, None, class_list,
                      ids=col("id", np.int64), observations=col("observations", np.int64),
                      first_seq=col("first_seq", np.int64), last_seq=col("last_seq", np.int64))


# -- asking the mapper for more than the map ------------------------------------------------------
MAP_QUERY_OPTIONS = ("provenance", "trajectory")


def map_selector(job: str, *options: str) -> str:
    """The selector of a job's map query; ``options`` (of :data:`MAP_QUERY_OPTIONS`) ask the
    mapper to add each object's provenance and the camera trajectory to the snapshot."""
    bad = [o for o in options if o not in MAP_QUERY_OPTIONS]
    if bad:
        raise ValueError(f"map query options must be among {MAP_QUERY_OPTIONS}, got {bad}")
    return keys.map_(job) + ("?" + ";".join(options) if options else "")


def job_message(cls, key: str, payload: bytes):
    """A message of one job's key, decoded (``cls.decode``) and held to its key: a payload whose
    ``job`` is not the key's job is refused (ProtoError naming ``job``), as is a key that names
    no job. The one place key and payload are made to agree, for every message kind a job's keys
    carry."""
    msg = cls.decode(payload)
    try:
        expected = keys.parse_job(key)
    except ValueError as e:
        raise ProtoError("job", str(e)) from None
    if msg.job != expected:
        raise ProtoError("job", f"{msg.job!r} does not match the key's job {expected!r}")
    return msg


def job_control(key: str, payload: bytes) -> Control:
    """A Control of a job's ``lifecycle`` or ``control`` key (:func:`job_message`), whose action
    that key carries: ``end-of-stream`` and ``cancel`` on ``lifecycle`` (which only the coordinator
    may put on; a job's start, end and deletion go to its owners' owner keys), only
    ``end-of-stream`` on ``control`` (a live job's bridge, to the coordinator); any other is
    refused (ProtoError naming ``action``)."""
    msg = job_message(Control, key, payload)
    lifecycle = key.rsplit("/", 1)[-1] == "lifecycle"
    allowed = COORDINATOR_ACTIONS if lifecycle else BRIDGE_ACTIONS
    if msg.action not in allowed:
        raise ProtoError("action", f"{msg.action!r} is not taken on a job's {'lifecycle' if lifecycle else 'control'} "
                                   f"key (only {', '.join(allowed)})")
    return msg


def query_map(session, job: str, timeout: float, *options: str) -> tuple[bytes | None, bool]:
    """The mapper's answer to a job's map query (selector :func:`map_selector`): (its encoded
    MapSnapshot or None, whether a mapper answered at all: an ErrorReply, no map for the job, is an
    answer; zenoh's own timeout is none)."""
    answered = False
    for reply in session.get(map_selector(job, *options), timeout=timeout):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes(), True
        try:
            ErrorReply.decode(reply.err.payload.to_bytes())
            answered = True
        except (ProtoError, ValueError):
            pass
    return None, answered


def map_query_options(parameters) -> set[str]:
    """The options a map query's selector parameters ask for (unknown ones ignored)."""
    return {o for o in MAP_QUERY_OPTIONS if parameters is not None and o in parameters}

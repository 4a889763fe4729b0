"""The message types of the bus (docs/architecture.md), each with ``encode() -> bytes`` and ``decode(bytes)``.

Per-object quantities of 3D proposals, fused objects and map objects travel as stacked arrays
(``centroids`` (N, 3), ``probs`` (N, C), ...) rather than one map per object: one validation per
field instead of per object, and no per-object msgpack overhead. 2D instances travel one map
each because their masks differ in size: each mask is cropped to its box and bit-packed.

A message names its class list by id (``class_list``) and its probability vectors are C wide,
the same C throughout the message; the decoders check that, and which ids there are and how many
classes each has is the vocabulary's (``fusemap.types.CLASS_LISTS``), checked by
``fusemap.runtime.wire`` when it converts a message. Likewise a fused detection's provenance is
a name and a map object's sightings index B branches (``branch_counts`` is (N, B)); the names
are ``fusemap.types.PROVENANCE``.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from proto import keys
from proto.checks import check_intrinsics, check_pose
from proto.codec import Fields, ProtoError, decode, encode

# the largest seq (and frame count) a message may carry: the largest integer a JSON client (the
# viewer, any REST client) holds exactly, and far from int64's end, so no sum or +1 overflows
MAX_SEQ = 2**53 - 1

MAX_SIDE = 8192


def _class_list(f: Fields, key: str = "class_list") -> str:
    """The id of the class list the message's probability vectors are over (what it names is
    checked where the message is converted: ``fusemap.runtime.wire``)."""
    return f.str(key, check=lambda v: keys.check_id("class list id", v))


def _job(f: Fields) -> str:
    return f.str("job", check=lambda v: keys.check_id("job id", v))


@dataclass
class FrameMessage:
    """One RGB-D frame of a job on ``fusemap/jobs/{job}/frames`` (and the detector queries)."""

    job: str
    seq: int
    stamp: float
    rgb: np.ndarray                 # (H, W, 3) uint8
    depth: np.ndarray               # (H, W) uint16 millimetres or float32 metres, 0 = no return
    K: np.ndarray                   # (3, 3)
    T_map_cam: np.ndarray           # (4, 4) rigid
    class_list: str = "benchbot"
    token: str = ""                 # the job's token (its source's, or its bridge's): fusion checks it
    TYPE = "frame"

    def encode(self) -> bytes:
        body = {"type": self.TYPE, "job": self.job, "seq": int(self.seq), "stamp": float(self.stamp),
                "rgb": self.rgb, "depth": self.depth,
                "depth_unit": "mm" if self.depth.dtype == np.uint16 else "m",
                "K": np.asarray(self.K, np.float64), "T_map_cam": np.asarray(self.T_map_cam, np.float64),
                "class_list": self.class_list}
        if self.token:
            body["token"] = self.token
        return encode(body)

    @classmethod
    def decode(cls, payload: bytes) -> "FrameMessage":
        f = decode(payload, cls.TYPE)
        rgb = f.array("rgb", dtypes=[np.uint8], shape=(None, None, 3))
        h, w = rgb.shape[:2]
        if not (1 <= h <= MAX_SIDE and 1 <= w <= MAX_SIDE):
            raise ProtoError("rgb", f"image size {w}x{h} outside 1..{MAX_SIDE}")
        unit = f.str("depth_unit", choices=("mm", "m"))
        depth = f.array("depth", dtypes=[np.uint16] if unit == "mm" else [np.float32], shape=(h, w))
        K = f.array("K", dtypes=[np.float64], shape=(3, 3), finite=True)
        T = f.array("T_map_cam", dtypes=[np.float64], shape=(4, 4), finite=True)
        check_intrinsics(K, "K")
        check_pose(T, "T_map_cam")
        return cls(_job(f), f.int("seq", lo=0, hi=MAX_SEQ), f.float("stamp"), rgb, depth, K, T, _class_list(f),
                   f.str("token", optional=True, default="", check=_token))


def pack_mask(mask: np.ndarray) -> dict:
    m = np.asarray(mask, bool)
    return {"shape": list(m.shape), "bits": np.packbits(m, axis=None).tobytes()}


def unpack_mask(f: Fields, key: str, shape: tuple[int, int]) -> np.ndarray:
    m = f.map(key)
    shp = m.raw("shape", optional=False)
    bits = m.raw("bits", optional=False)
    if not isinstance(shp, list) or [int(s) for s in shp] != list(shape) or not all(isinstance(s, int) for s in shp):
        raise ProtoError(m.path + ".shape", f"must equal the box size {list(shape)}, got {shp!r}")
    if not isinstance(bits, (bytes, bytearray)) or len(bits) != (shape[0] * shape[1] + 7) // 8:
        raise ProtoError(m.path + ".bits", f"must be {(shape[0] * shape[1] + 7) // 8} bytes of packed bits")
    return np.unpackbits(np.frombuffer(bits, np.uint8), count=shape[0] * shape[1]).reshape(shape).astype(bool)


@dataclass
class Detection2D:
    box: tuple[int, int, int, int]        # x0, y0, x1, y1 pixels, x1 > x0, y1 > y0
    mask: np.ndarray                      # (y1 - y0, x1 - x0) bool, cropped to the box
    probs: np.ndarray                     # (C,) float32, sums to 1
    score: float


def _probs(f: Fields, key: str, rows: int | None = None, width: int | None = None) -> np.ndarray:
    """A probability vector (``rows`` None) or ``rows`` of them, each summing to 1; ``width``
    the number of classes when an earlier field of the message fixed it."""
    shape = (width,) if rows is None else (rows, width)
    p = f.array(key, dtypes=[np.float32], shape=shape, finite=True, lo=0.0, hi=1.0 + 1e-4)
    s = p.sum(axis=-1)
    if np.size(s) and np.any(np.abs(s - 1.0) > 1e-3):
        raise ProtoError(f"{f.path + '.' if f.path else ''}{key}", "probability rows must sum to 1")
    return p


@dataclass
class Detections2D:
    job: str
    seq: int
    width: int
    height: int
    instances: list[Detection2D]
    model: str = ""
    worker: str = ""
    seconds: float = 0.0
    class_list: str = "benchbot"
    TYPE = "detections2d"

    def encode(self) -> bytes:
        return encode({"type": self.TYPE, "job": self.job, "seq": int(self.seq), "width": int(self.width),
                       "height": int(self.height), "model": self.model, "worker": self.worker,
                       "seconds": float(self.seconds), "class_list": self.class_list,
                       "instances": [{"box": [int(v) for v in d.box], "mask": pack_mask(d.mask),
                                      "probs": np.asarray(d.probs, np.float32), "score": float(d.score)}
                                     for d in self.instances]})

    @classmethod
    def decode(cls, payload: bytes) -> "Detections2D":
        f = decode(payload, cls.TYPE)
        width, height = f.int("width", 1, MAX_SIDE), f.int("height", 1, MAX_SIDE)
        cl = _class_list(f)
        out, n_classes = [], None
        for d in f.list("instances", max_len=10_000):
            box = d.raw("box", optional=False)
            if (not isinstance(box, list) or len(box) != 4 or not all(isinstance(v, int) and not isinstance(v, bool) for v in box)
                    or not (0 <= box[0] < box[2] <= width and 0 <= box[1] < box[3] <= height)):
                raise ProtoError(d.path + ".box", f"must be 4 integers x0 < x1 <= {width}, y0 < y1 <= {height}; got {box!r}")
            mask = unpack_mask(d, "mask", (box[3] - box[1], box[2] - box[0]))
            probs = _probs(d, "probs", width=n_classes)               # every instance over the same classes
            n_classes = len(probs)
            out.append(Detection2D(tuple(box), mask, probs, d.float("score", 0.0, 1.0)))
        return cls(_job(f), f.int("seq", lo=0, hi=MAX_SEQ), width, height, out, f.str("model", optional=True, default=""),
                   f.str("worker", optional=True, default=""), f.float("seconds", lo=0.0, optional=True, default=0.0), cl)

    def full_masks(self) -> np.ndarray:
        """(N, H, W) bool masks in the full image."""
        m = np.zeros((len(self.instances), self.height, self.width), bool)
        for i, d in enumerate(self.instances):
            x0, y0, x1, y1 = d.box
            m[i, y0:y1, x0:x1] = d.mask
        return m


def _boxes(f: Fields, with_support: bool = False):
    c = f.array("centroids", dtypes=[np.float64], shape=(None, 3), finite=True)
    n = len(c)
    e = f.array("extents", dtypes=[np.float64], shape=(n, 3), finite=True, lo=0.0)
    p = _probs(f, "probs", rows=n)
    s = f.array("scores", dtypes=[np.float32], shape=(n,), finite=True, lo=0.0, hi=1.0)
    sup = f.array("support", dtypes=[np.int64], shape=(n,), lo=0) if with_support else None
    return c, e, p, s, sup


def pack_points(points, n: int) -> dict:
    """Optional per-detection point sets as two fields: ``points`` (M, 3) float32 map-frame
    points of all detections in order and ``point_counts`` (n,) int32 (0 where unknown).
    ``points`` is None or a sequence of n entries, each None or a (k, 3) array."""
    if points is None:
        return {}
    sets = [np.zeros((0, 3), np.float32) if p is None else np.asarray(p, np.float32).reshape(-1, 3) for p in points]
    if len(sets) != n:
        raise ValueError(f"points must hold one entry per detection ({n}), got {len(sets)}")
    return {"points": np.concatenate(sets) if sets else np.zeros((0, 3), np.float32),
            "point_counts": np.array([len(p) for p in sets], np.int32)}


def _points(f: Fields, n: int) -> list | None:
    """The per-detection point sets of :func:`pack_points` (None when the sender sent none)."""
    counts = f.array("point_counts", dtypes=[np.int32], shape=(n,), lo=0, optional=True)
    if counts is None:
        return None
    pts = f.array("points", dtypes=[np.float32], shape=(int(counts.sum()), 3), finite=True)
    return [p if len(p) else None for p in np.split(pts, np.cumsum(counts)[:-1])] if n else []


SEG_MAX_STRIDE = 64
_LABEL_DTYPES = (np.dtype(np.uint8), np.dtype("<u2"), np.dtype("<i4"))


def pack_labels(labels: np.ndarray, n_segments: int) -> dict:
    """A label image (H, W) as its smallest dtype (uint8, uint16 or int32 for its largest label
    ``n_segments``), C order, zlib-compressed."""
    labels = np.asarray(labels)
    if labels.ndim != 2 or labels.dtype.kind not in "iu" or (labels.size and not 0 <= labels.min() <= labels.max() <= n_segments):
        raise ValueError(f"labels must be an (H, W) integer image of values in 0..{n_segments}")
    dt = next(d for d in _LABEL_DTYPES if n_segments <= np.iinfo(d).max)
    a = np.ascontiguousarray(labels, dtype=dt)
    return {"shape": [int(v) for v in a.shape], "dtype": dt.str, "zlib": zlib.compress(a.tobytes(), 1)}


def unpack_labels(f: Fields, key: str, n_labels: int) -> np.ndarray:
    """The label image of :func:`pack_labels` (int32), each label below ``n_labels``."""
    m = f.map(key)
    shp = m.raw("shape", optional=False)
    if (not isinstance(shp, list) or len(shp) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= MAX_SIDE for v in shp)):
        raise ProtoError(m.path + ".shape", f"must be [height, width] in 1..{MAX_SIDE}, got {shp!r}")
    dt = m.str("dtype", choices=[d.str for d in _LABEL_DTYPES])
    data = m.raw("zlib", optional=False)
    if not isinstance(data, (bytes, bytearray)):
        raise ProtoError(m.path + ".zlib", f"must be bytes, got {type(data).__name__}")
    size = shp[0] * shp[1] * np.dtype(dt).itemsize
    z = zlib.decompressobj()
    try:
        raw = z.decompress(bytes(data), size + 1)        # never inflates past one byte over the image
    except zlib.error as e:
        raise ProtoError(m.path + ".zlib", f"is not zlib data ({e})") from None
    if len(raw) != size or not z.eof or z.unconsumed_tail:
        raise ProtoError(m.path + ".zlib", f"must inflate to exactly {size} bytes ({shp[0]}x{shp[1]} of {dt})")
    labels = np.frombuffer(raw, np.dtype(dt)).reshape(shp)
    if labels.min() < 0 or labels.max() >= n_labels:
        raise ProtoError(m.path, f"labels must lie in 0..{n_labels - 1} (one kind per label)")
    return labels.astype(np.int32)


@dataclass
class Detections3D:
    """A 3D branch's proposals for one frame; optionally the depth segmentation they came from
    (``seg_labels`` (h, w) on the frame's every ``seg_stride``-th pixel, 0 = none, and
    ``seg_kinds`` (S + 1,) int8 into none/object/floor/wall/ceiling, ``seg_floor`` the floor's
    map-frame height or None), so the fusion need not segment the frame again."""

    job: str
    seq: int
    centroids: np.ndarray            # (N, 3) map frame
    extents: np.ndarray              # (N, 3)
    probs: np.ndarray                # (N, C) float32
    scores: np.ndarray               # (N,) float32
    support: np.ndarray              # (N,) int64 points behind each proposal
    method: str = ""
    worker: str = ""
    seconds: float = 0.0
    class_list: str = "benchbot"
    points: list | None = None       # per proposal (k, 3) float32 map-frame points, or None
    seg_labels: np.ndarray | None = None     # (h, w) integer labels 0..S, or None
    seg_kinds: np.ndarray | None = None      # (S + 1,) int8, kinds[0] = 0 (none)
    seg_floor: float | None = None           # floor height (map z), None when none was seen
    seg_stride: int = 1                      # the labels' grid: every seg_stride-th row and column
    TYPE = "detections3d"

    def encode(self) -> bytes:
        body = {"type": self.TYPE, "job": self.job, "seq": int(self.seq), "method": self.method,
                "worker": self.worker, "seconds": float(self.seconds), "class_list": self.class_list,
                "centroids": np.asarray(self.centroids, np.float64).reshape(-1, 3),
                "extents": np.asarray(self.extents, np.float64).reshape(-1, 3),
                "probs": np.asarray(self.probs, np.float32), "scores": np.asarray(self.scores, np.float32),
                "support": np.asarray(self.support, np.int64),
                **pack_points(self.points, len(np.asarray(self.scores).reshape(-1)))}
        if self.seg_labels is not None:
            kinds = np.asarray(self.seg_kinds, np.int8).reshape(-1)
            seg = {"labels": pack_labels(self.seg_labels, len(kinds) - 1), "kinds": kinds,
                   "stride": int(self.seg_stride)}
            if self.seg_floor is not None:
                seg["floor_height"] = float(self.seg_floor)
            body["segmentation"] = seg
        return encode(body)

    @classmethod
    def decode(cls, payload: bytes) -> "Detections3D":
        f = decode(payload, cls.TYPE)
        cl = _class_list(f)
        c, e, p, s, sup = _boxes(f, with_support=True)
        msg = cls(_job(f), f.int("seq", lo=0, hi=MAX_SEQ), c, e, p, s, sup, f.str("method", optional=True, default=""),
                  f.str("worker", optional=True, default=""), f.float("seconds", lo=0.0, optional=True, default=0.0), cl,
                  _points(f, len(c)))
        seg = f.map("segmentation", optional=True)
        if seg is not None:
            # kind 0 is "none", label 0's; what the other kinds are is the depth segmentation's, which
            # checks them when it rebuilds itself (fusemap.runtime.wire_segmentation)
            kinds = seg.array("kinds", dtypes=[np.int8], shape=(None,), lo=0)
            if not len(kinds) or kinds[0] != 0:
                raise ProtoError(seg.path + ".kinds", "must start with kind 0 (none) for label 0")
            msg.seg_kinds = kinds.copy()
            msg.seg_labels = unpack_labels(seg, "labels", len(kinds))
            msg.seg_stride = seg.int("stride", lo=1, hi=SEG_MAX_STRIDE)
            msg.seg_floor = seg.float("floor_height", optional=True)
        return msg


@dataclass
class FusedDetections:
    job: str
    seq: int
    stamp: float
    mode: str
    centroids: np.ndarray
    extents: np.ndarray
    probs: np.ndarray
    scores: np.ndarray
    provenance: list[str]
    late: list[str] = field(default_factory=list)        # branches that missed the deadline
    timings: dict = field(default_factory=dict)          # stage -> seconds
    class_list: str = "benchbot"
    T_map_cam: np.ndarray | None = None                  # (4, 4) the frame's camera pose (optional)
    points: list | None = None                           # per detection (k, 3) float32 map-frame points
    view_depth: np.ndarray | None = None                 # (h, w) uint16 mm: the frame's depth, subsampled
    view_K: np.ndarray | None = None                     # (3, 3) intrinsics of view_depth
    skipped: str | None = None                           # not mapped, and why (SKIP_REASONS): no detections then
    TYPE = "fused"

    def encode(self) -> bytes:
        body = {"type": self.TYPE, "job": self.job, "seq": int(self.seq), "stamp": float(self.stamp),
                "mode": self.mode, "class_list": self.class_list,
                "centroids": np.asarray(self.centroids, np.float64).reshape(-1, 3),
                "extents": np.asarray(self.extents, np.float64).reshape(-1, 3),
                "probs": np.asarray(self.probs, np.float32), "scores": np.asarray(self.scores, np.float32),
                "provenance": list(self.provenance), "late": list(self.late),
                "timings": {str(k): float(v) for k, v in self.timings.items()}}
        if self.T_map_cam is not None:
            body["T_map_cam"] = np.asarray(self.T_map_cam, np.float64)
        body.update(pack_points(self.points, len(body["scores"])))
        if self.view_depth is not None:
            body["view_depth"] = np.asarray(self.view_depth, np.uint16)
            body["view_K"] = np.asarray(self.view_K, np.float64)
        if self.skipped is not None:
            body["skipped"] = str(self.skipped)
        return encode(body)

    @classmethod
    def decode(cls, payload: bytes) -> "FusedDetections":
        f = decode(payload, cls.TYPE)
        cl = _class_list(f)
        c, e, p, s, _ = _boxes(f)
        prov = f.strs("provenance")
        if len(prov) != len(c):
            raise ProtoError("provenance", f"must be {len(c)} entries, one branch name per detection")
        late = f.strs("late", optional=True) or []
        tm = f.map("timings", optional=True)
        timings = {k: tm.float(k, lo=0.0) for k in tm.body} if tm is not None else {}
        view_depth = f.array("view_depth", dtypes=[np.uint16], shape=(None, None), optional=True)
        view_K = None
        if view_depth is not None:
            view_K = f.array("view_K", dtypes=[np.float64], shape=(3, 3), finite=True)
            check_intrinsics(view_K, "view_K")
        skipped = _skipped(f)
        if skipped is not None and len(c):
            raise ProtoError("skipped", f"a skipped frame carries no detections, this one {len(c)}")
        return cls(_job(f), f.int("seq", lo=0, hi=MAX_SEQ), f.float("stamp"), f.str("mode"), c, e, p, s, prov, late, timings, cl,
                   _optional_pose(f, "T_map_cam"), _points(f, len(c)), view_depth, view_K, skipped)


#: why fusion skipped a frame (FusedDetections.skipped): ``keyframe``, the camera had not moved or
#: turned enough since the last frame mapped (the job's keyframe policy); ``lag``, it waited past
#: the live job's ``max_lag`` for its turn
SKIP_REASONS = ("keyframe", "lag")


def _skipped(f) -> str | None:
    return f.str("skipped", choices=SKIP_REASONS, optional=True)


@dataclass
class FusedProgress:
    """What a FusedDetections says of a job's progress, read without its detections (the
    coordinator's counts and the source's back-pressure need no more): the envelope, ``job``,
    ``seq``, the stage ``timings`` and the ``late`` branches, checked as the full decoder checks
    them; the mapper validates the whole message."""

    job: str
    seq: int
    timings: dict
    late: list
    skipped: str | None = None

    @classmethod
    def decode(cls, payload: bytes) -> "FusedProgress":
        f = decode(payload, FusedDetections.TYPE)
        tm = f.map("timings", optional=True)
        timings = {k: tm.float(k, lo=0.0) for k in tm.body} if tm is not None else {}
        return cls(_job(f), f.int("seq", lo=0, hi=MAX_SEQ), timings, f.strs("late", optional=True) or [], _skipped(f))


def _optional_pose(f: Fields, key: str) -> np.ndarray | None:
    """An optional rigid 4x4 camera pose (absent in messages from older senders)."""
    T = f.array(key, dtypes=[np.float64], shape=(4, 4), finite=True, optional=True)
    if T is not None:
        check_pose(T, key)
    return T


@dataclass
class MapObject:
    id: int
    centroid: np.ndarray
    extent: np.ndarray
    probs: np.ndarray
    observations: int
    first_seq: int
    last_seq: int
    # where it came from (optional; absent in messages from older mappers):
    sightings: np.ndarray | None = None          # (k, 2) int64: [seq, branch] of the latest observations;
                                                 # branch indexes fusemap.types.PROVENANCE, -1 = unknown
    branch_counts: np.ndarray | None = None      # (B,) int64 observations per branch (B = 3: 2d, 3d, both)


class MapObjectRows(Sequence):
    """Map objects as the stacked arrays they travel as, read as a list of :class:`MapObject`.

    What :meth:`MapSnapshot.decode` and :meth:`MapUpdate.decode` give (and what
    ``fusemap.runtime.wire.map_object_list`` builds): encoding it again and converting it with
    ``fusemap.runtime.wire.map_objects`` use the arrays as they are, without a Python object per
    map object. Indexing or iterating builds the MapObject list once and keeps it; from then on
    that list is what the rows are (a caller may change its objects), and it is what is encoded.
    The arrays are ``ids`` (N,) int64, ``centroids`` / ``extents`` (N, 3) float64, ``probs``
    (N, C) float32, ``observations`` / ``first_seq`` / ``last_seq`` (N,) int64 and, when the
    objects carry provenance, ``sighting_counts`` (N,), ``sightings`` (sum, 2) and
    ``branch_counts`` (N, B) int64 (B branches, :class:`MapObject`).
    """

    FIELDS = ("ids", "centroids", "extents", "probs", "observations", "first_seq", "last_seq")
    PROVENANCE_FIELDS = ("sighting_counts", "sightings", "branch_counts")

    def __init__(self, ids, centroids, extents, probs, observations, first_seq, last_seq,
                 sighting_counts=None, sightings=None, branch_counts=None):
        self.ids, self.centroids, self.extents, self.probs = ids, centroids, extents, probs
        self.observations, self.first_seq, self.last_seq = observations, first_seq, last_seq
        self.sighting_counts, self.sightings, self.branch_counts = sighting_counts, sightings, branch_counts
        self._list: list[MapObject] | None = None

    @property
    def has_provenance(self) -> bool:
        return self.sighting_counts is not None

    @property
    def materialised(self) -> bool:
        """Whether the MapObject list was built (then it, not the arrays, is what the rows are)."""
        return self._list is not None

    def as_list(self) -> list[MapObject]:
        if self._list is None:
            c, e, p = self.centroids, self.extents, self.probs
            objects = [MapObject(int(i), c[k], e[k], p[k], int(o), int(a), int(b))
                       for k, (i, o, a, b) in enumerate(zip(self.ids.tolist(), self.observations.tolist(),
                                                            self.first_seq.tolist(), self.last_seq.tolist()))]
            if self.has_provenance:
                ends = np.cumsum(self.sighting_counts)
                for k, obj in enumerate(objects):
                    obj.sightings = self.sightings[ends[k] - self.sighting_counts[k]:ends[k]]
                    obj.branch_counts = self.branch_counts[k]
            self._list = objects
        return self._list

    def __len__(self) -> int:
        return len(self._list) if self._list is not None else len(self.ids)

    def __getitem__(self, index):
        return self.as_list()[index]

    def __iter__(self):
        return iter(self.as_list())

    def __eq__(self, other):
        return list(self) == list(other) if isinstance(other, (list, tuple, Sequence)) else NotImplemented

    def __repr__(self) -> str:
        return f"MapObjectRows({len(self)} objects{', with provenance' if self.has_provenance else ''})"

    def packed(self) -> dict:
        """The message fields of these objects (the arrays as they are, when not materialised)."""
        if self._list is not None:
            return _pack_object_list(self._list)
        n = len(self.ids)
        body = {"ids": np.asarray(self.ids, np.int64),
                "centroids": np.asarray(self.centroids, np.float64).reshape(n, 3),
                "extents": np.asarray(self.extents, np.float64).reshape(n, 3),
                "probs": _stacked(self.probs, n, np.float32),
                "scores": np.ones(n, np.float32),
                "observations": np.asarray(self.observations, np.int64),
                "first_seq": np.asarray(self.first_seq, np.int64),
                "last_seq": np.asarray(self.last_seq, np.int64)}
        if self.has_provenance:
            body["sighting_counts"] = np.asarray(self.sighting_counts, np.int64)
            body["sightings"] = np.asarray(self.sightings, np.int64).reshape(-1, 2)
            body["branch_counts"] = _stacked(self.branch_counts, n, np.int64)
        return body


def _stacked(rows, n: int, dtype) -> np.ndarray:
    """``rows`` as an (n, k) array; with no rows, k is their own width (0 when they have none)."""
    a = np.asarray(rows, dtype)
    return a.reshape(n, -1) if n else a.reshape(0, a.shape[-1] if a.ndim == 2 else 0)


def _map_objects(f: Fields) -> MapObjectRows:
    c, e, p, s, _ = _boxes(f)
    n = len(c)
    ids = f.array("ids", dtypes=[np.int64], shape=(n,), lo=0)
    obs = f.array("observations", dtypes=[np.int64], shape=(n,), lo=1)
    first = f.array("first_seq", dtypes=[np.int64], shape=(n,), lo=0, hi=MAX_SEQ)
    last = f.array("last_seq", dtypes=[np.int64], shape=(n,), lo=0, hi=MAX_SEQ)
    if np.any(last < first):
        raise ProtoError("last_seq", "must not be before first_seq")
    counts = f.array("sighting_counts", dtypes=[np.int64], shape=(n,), lo=0, optional=True)
    sightings = branch_counts = None
    if counts is not None:
        branch_counts = f.array("branch_counts", dtypes=[np.int64], shape=(n, None), lo=0)
        branches = branch_counts.shape[1]
        sightings = f.array("sightings", dtypes=[np.int64], shape=(int(counts.sum()), 2))
        if len(sightings) and (sightings[:, 0].min() < 0 or sightings[:, 1].min() < -1
                               or sightings[:, 1].max() >= branches):
            raise ProtoError("sightings", f"must be [seq >= 0, branch in -1..{branches - 1}] rows "
                                          f"({branches} branches are counted)")
    return MapObjectRows(ids, c, e, p, obs, first, last, counts, sightings, branch_counts)


def _pack_objects(objects) -> dict:
    """The message fields of map objects: a :class:`MapObjectRows` as its arrays, a list of
    MapObject stacked."""
    if isinstance(objects, MapObjectRows):
        return objects.packed()
    return _pack_object_list(list(objects))


def _pack_object_list(objects: list[MapObject]) -> dict:
    return {"ids": np.array([o.id for o in objects], np.int64),
            "centroids": np.array([o.centroid for o in objects], np.float64).reshape(-1, 3),
            "extents": np.array([o.extent for o in objects], np.float64).reshape(-1, 3),
            "probs": _stacked([o.probs for o in objects], len(objects), np.float32),
            "scores": np.ones(len(objects), np.float32),
            "observations": np.array([o.observations for o in objects], np.int64),
            "first_seq": np.array([o.first_seq for o in objects], np.int64),
            "last_seq": np.array([o.last_seq for o in objects], np.int64),
            **_pack_provenance(objects)}


def _pack_provenance(objects: list[MapObject]) -> dict:
    """The optional provenance fields, when any object carries them (the others' are empty: no
    sightings, zero counts over as many branches as the objects that have counts)."""
    if not any(o.sightings is not None or o.branch_counts is not None for o in objects):
        return {}
    rows = [np.asarray(o.sightings if o.sightings is not None else np.zeros((0, 2)), np.int64).reshape(-1, 2)
            for o in objects]
    branches = next((len(o.branch_counts) for o in objects if o.branch_counts is not None), 0)
    return {"sighting_counts": np.array([len(r) for r in rows], np.int64),
            "sightings": np.concatenate(rows) if rows else np.zeros((0, 2), np.int64),
            "branch_counts": np.array([np.zeros(branches) if o.branch_counts is None else o.branch_counts
                                       for o in objects], np.int64).reshape(len(objects), branches)}


@dataclass
class MapUpdate:
    job: str
    seq: int
    changed: list[MapObject]                     # or MapObjectRows (decoded: always)
    removed: list[int] = field(default_factory=list)
    class_list: str = "benchbot"
    T_map_cam: np.ndarray | None = None          # (4, 4) the camera pose of frame ``seq`` (optional)
    TYPE = "map_update"

    def encode(self) -> bytes:
        body = {"type": self.TYPE, "job": self.job, "seq": int(self.seq), "class_list": self.class_list,
                **_pack_objects(self.changed), "removed": np.array(self.removed, np.int64)}
        if self.T_map_cam is not None:
            body["T_map_cam"] = np.asarray(self.T_map_cam, np.float64)
        return encode(body)

    @classmethod
    def decode(cls, payload: bytes) -> "MapUpdate":
        f = decode(payload, cls.TYPE)
        cl = _class_list(f)
        objs = _map_objects(f)
        removed = f.array("removed", dtypes=[np.int64], shape=(None,), lo=0)
        return cls(_job(f), f.int("seq", lo=0, hi=MAX_SEQ), objs, [int(x) for x in removed], cl, _optional_pose(f, "T_map_cam"))


@dataclass
class MapSnapshot:
    job: str
    objects: list[MapObject]                     # or MapObjectRows (decoded: always)
    frames: int = 0
    complete: bool = False
    class_list: str = "benchbot"
    # the camera trajectory (optional; the mapper adds it when the query asks for ``trajectory``):
    trajectory_seqs: np.ndarray | None = None    # (K,) int64 frames, ascending
    trajectory: np.ndarray | None = None         # (K, 4, 4) float64 their T_map_cam
    # delivery: None until the mapper has the job's end-of-stream; then the announced seqs
    # (0 .. frames-1 less the end-of-stream's ``skip``) not integrated (for a complete map: those
    # it completed without)
    missing: np.ndarray | None = None            # (M,) int64, ascending
    TYPE = "map_snapshot"

    def encode(self) -> bytes:
        body = {"type": self.TYPE, "job": self.job, "frames": int(self.frames), "complete": bool(self.complete),
                "class_list": self.class_list, **_pack_objects(self.objects)}
        if self.trajectory is not None:
            poses = np.asarray(self.trajectory, np.float64).reshape(-1, 4, 4)
            body["trajectory"] = poses
            body["trajectory_seqs"] = np.asarray(
                self.trajectory_seqs if self.trajectory_seqs is not None else np.arange(len(poses)), np.int64)
        if self.missing is not None:
            body["missing"] = np.asarray(self.missing, np.int64).reshape(-1)
        return encode(body)

    @classmethod
    def decode(cls, payload: bytes) -> "MapSnapshot":
        f = decode(payload, cls.TYPE)
        cl = _class_list(f)
        complete = f.raw("complete", optional=False)
        if not isinstance(complete, bool):
            raise ProtoError("complete", "must be true or false")
        poses = f.array("trajectory", dtypes=[np.float64], shape=(None, 4, 4), finite=True, optional=True)
        seqs = None
        if poses is not None:
            seqs = f.array("trajectory_seqs", dtypes=[np.int64], shape=(len(poses),), lo=0, hi=MAX_SEQ)
        missing = f.array("missing", dtypes=[np.int64], shape=(None,), lo=0, hi=MAX_SEQ, optional=True)
        return cls(_job(f), _map_objects(f), f.int("frames", lo=0), complete, cl, seqs, poses,
                   missing)


# delete: drop the job's map for good; ended: the job is over (its owners release its frames and
# fused keys; the mapper keeps the map)
CONTROL_ACTIONS = ("start", "end-of-stream", "cancel", "delete", "ended")
OWNER_ROLES = ("fusion", "mapper")                   # the services partitioned by job (keys.owner)
# who may send which: the coordinator, a job's owner, sends end-of-stream and cancel on the job's
# lifecycle key (only its role may put there) and start, ended and delete on each owner's owner key
# (keys.owner: only its role may ask there); a live job's bridge sends its end-of-stream, with the
# job's bridge token, on the job's control key, which only the coordinator reads (keys.control)
COORDINATOR_ACTIONS = ("end-of-stream", "cancel")
BRIDGE_ACTIONS = ("end-of-stream",)
MAX_TOKEN = 256                                      # characters of a bridge token, at most


@dataclass
class Control:
    job: str
    action: str
    options: dict = field(default_factory=dict)        # pipeline mode and its settings (start)
    frames: int | None = None                          # frames sent (end-of-stream): seqs 0 .. frames-1
    skip: np.ndarray | None = None                     # end-of-stream: seqs of those that will never come
    token: str = ""                                    # a bridge's end-of-stream: the job's bridge token
    token_sha256: str = ""                             # start: the SHA-256 (hex) of the token the job's frames carry
    owners: dict = field(default_factory=dict)         # start: the instance of each of OWNER_ROLES that owns the job
    previous: str = ""                                 # start of a moved job: the mapper instance that owned it
    TYPE = "control"

    def encode(self) -> bytes:
        body = {"type": self.TYPE, "job": self.job, "action": self.action, "options": self.options}
        if self.frames is not None:
            body["frames"] = int(self.frames)
        if self.skip is not None:
            body["skip"] = np.asarray(self.skip, np.int64).reshape(-1)
        if self.token:
            body["token"] = self.token
        if self.token_sha256:
            body["token_sha256"] = self.token_sha256
        if self.owners:
            body["owners"] = dict(self.owners)
        if self.previous:
            body["previous"] = self.previous
        return encode(body)

    @classmethod
    def decode(cls, payload: bytes) -> "Control":
        f = decode(payload, cls.TYPE)
        opts = f.map("options", optional=True)
        return cls(_job(f), f.str("action", choices=CONTROL_ACTIONS), dict(opts.body) if opts else {},
                   f.int("frames", lo=0, hi=MAX_SEQ, optional=True),
                   f.array("skip", dtypes=[np.int64], shape=(None,), lo=0, hi=MAX_SEQ, optional=True),
                   f.str("token", optional=True, default="", check=_token),
                   f.str("token_sha256", optional=True, default="", check=_token),
                   _owners(f), f.str("previous", optional=True, default="", check=_instance))


def _owners(f) -> dict:
    """A start control's owners: {role: instance id} for roles of OWNER_ROLES."""
    owners = f.map("owners", optional=True)
    if owners is None:
        return {}
    out = {}
    for role in owners.body:
        if role not in OWNER_ROLES:
            raise ProtoError("owners", f"unknown role {role!r}: one of {OWNER_ROLES}")
        out[role] = owners.str(role, check=_instance)
    return out


def _instance(value: str) -> None:
    if value:
        keys.check_id("instance id", value)


@dataclass
class Owned:
    """A fusion or mapper instance's answer to a Control on its owner key (:func:`proto.keys.owner`):
    it holds the job now (``start``: its keys are declared; ``frames``, the frames its map of the
    job has, for a mapper) or no longer (``ended``, ``delete``)."""

    job: str
    service: str
    instance: str
    action: str
    frames: int = 0
    TYPE = "owned"

    def encode(self) -> bytes:
        return encode({"type": self.TYPE, "job": self.job, "service": self.service, "instance": self.instance,
                       "action": self.action, "frames": int(self.frames)})

    @classmethod
    def decode(cls, payload: bytes) -> "Owned":
        f = decode(payload, cls.TYPE)
        return cls(_job(f), f.str("service", choices=OWNER_ROLES), f.str("instance", check=_instance),
                   f.str("action", choices=CONTROL_ACTIONS), f.int("frames", lo=0, hi=MAX_SEQ, optional=True, default=0))


def _token(value: str) -> None:
    if len(value) > MAX_TOKEN:
        raise ValueError(f"{len(value)} characters, at most {MAX_TOKEN}")


@dataclass
class ErrorReply:
    message: str
    field: str = ""
    code: str = "bad_request"
    TYPE = "error"

    def encode(self) -> bytes:
        return encode({"type": self.TYPE, "message": self.message, "field": self.field, "code": self.code})

    @classmethod
    def decode(cls, payload: bytes) -> "ErrorReply":
        f = decode(payload, cls.TYPE)
        return cls(f.str("message"), f.str("field", optional=True, default=""), f.str("code", optional=True, default=""))


SOURCE_KINDS = ("synthetic", "sequence")
SOURCE_STATES = ("opening", "streaming", "ended", "failed", "cancelled")   # ended: end-of-stream sent


@dataclass
class SourceRequest:
    """The API asks a source-service instance to stream a job's frames (a query on
    ``fusemap/source/{instance}/open``): a synthetic scene or a sequence path under the data root."""

    job: str
    source: str                                        # scene name (office:2) or a path relative to the data root
    kind: str                                          # one of SOURCE_KINDS
    mode: str = "fused+propsel"                        # the pipeline mode, for the start control
    options: dict = field(default_factory=dict)        # the job's options (seed, frames, size, time, fusion)
    window: int = 4                                    # frames sent but not yet fused, at most
    stall_timeout: float = 120.0                       # seconds without a fused frame (window full) before failing
    seqs: np.ndarray | None = None                     # a re-send: only these frames
    token: str = ""                                    # the job's token, for its frames (FrameMessage.token)
    TYPE = "source_request"

    def encode(self) -> bytes:
        body = {"type": self.TYPE, "job": self.job, "source": self.source, "kind": self.kind, "mode": self.mode,
                "options": self.options, "window": int(self.window), "stall_timeout": float(self.stall_timeout)}
        if self.seqs is not None:
            body["seqs"] = np.asarray(self.seqs, np.int64).reshape(-1)
        if self.token:
            body["token"] = self.token
        return encode(body)

    @classmethod
    def decode(cls, payload: bytes) -> "SourceRequest":
        f = decode(payload, cls.TYPE)
        opts = f.map("options", optional=True)
        return cls(_job(f), f.str("source"), f.str("kind", choices=SOURCE_KINDS), f.str("mode"),
                   dict(opts.body) if opts else {}, f.int("window", lo=1, hi=64),
                   f.float("stall_timeout", lo=1e-3),
                   f.array("seqs", dtypes=[np.int64], shape=(None,), lo=0, hi=MAX_SEQ, optional=True),
                   f.str("token", optional=True, default="", check=_token))


@dataclass
class SourceStatus:
    """Where a job's source stands, published by the source service on ``fusemap/jobs/{job}/source``
    at every change (and answered there as a queryable)."""

    job: str
    state: str                                         # one of SOURCE_STATES
    frames_total: int | None = None                    # known once the source is open
    frames_sent: int = 0
    error: str = ""                                    # with ``failed``: why
    ground_truth: dict | None = None                   # BenchBot object_map_ground_truth, when the source has one
    instance: str = ""                                 # the source-service instance streaming it
    TYPE = "source_status"

    def encode(self) -> bytes:
        body = {"type": self.TYPE, "job": self.job, "state": self.state, "frames_sent": int(self.frames_sent),
                "error": self.error, "instance": self.instance}
        if self.frames_total is not None:
            body["frames_total"] = int(self.frames_total)
        if self.ground_truth is not None:
            body["ground_truth"] = self.ground_truth
        return encode(body)

    @classmethod
    def decode(cls, payload: bytes) -> "SourceStatus":
        f = decode(payload, cls.TYPE)
        gt = f.map("ground_truth", optional=True)
        return cls(_job(f), f.str("state", choices=SOURCE_STATES), f.int("frames_total", lo=0, optional=True),
                   f.int("frames_sent", lo=0), f.str("error", optional=True, default=""),
                   dict(gt.body) if gt is not None else None, f.str("instance", optional=True, default=""))


@dataclass
class FrameError:
    """A frame of a job that a stage could not process (fusion publishes one on
    ``fusemap/jobs/{job}/errors`` for each frame it could not fuse): counted against the job."""

    job: str
    seq: int
    stage: str                                         # the stage that failed (``fusion``)
    error: str                                         # why, in words
    TYPE = "frame_error"

    def encode(self) -> bytes:
        return encode({"type": self.TYPE, "job": self.job, "seq": int(self.seq), "stage": self.stage,
                       "error": self.error[:2000]})

    @classmethod
    def decode(cls, payload: bytes) -> "FrameError":
        f = decode(payload, cls.TYPE)
        return cls(_job(f), f.int("seq", lo=0, hi=MAX_SEQ), f.str("stage"), f.str("error"))


JOB_COMMANDS = ("create", "get", "list", "cancel", "delete")


@dataclass
class JobCommand:
    """A request to the job coordinator (a query on ``fusemap/coordinator/jobs``): create a job
    (``source``, ``mode``, ``options``), get, cancel or delete one (``job``), or list them all
    (``state``: only those in it). Answered with a :class:`JobReply` or an :class:`ErrorReply`
    whose ``code`` names the refusal."""

    action: str                                        # one of JOB_COMMANDS
    job: str = ""                                      # get, cancel, delete
    source: str = ""                                   # create
    mode: str = ""                                     # create
    options: dict = field(default_factory=dict)        # create: the job's options (JSON values)
    state: str = ""                                    # list: only the jobs in this state ("": all)
    TYPE = "job_command"

    def encode(self) -> bytes:
        return encode({"type": self.TYPE, "action": self.action, "job": self.job, "source": self.source,
                       "mode": self.mode, "options": self.options, "state": self.state})

    @classmethod
    def decode(cls, payload: bytes) -> "JobCommand":
        f = decode(payload, cls.TYPE)
        action = f.str("action", choices=JOB_COMMANDS)
        job = f.str("job", optional=True, default="")
        if action in ("get", "cancel", "delete"):
            job = _job(f)
        opts = f.map("options", optional=True)
        return cls(action, job, f.str("source", optional=True, default=""), f.str("mode", optional=True, default=""),
                   dict(opts.body) if opts else {}, f.str("state", optional=True, default=""))


@dataclass
class JobReply:
    """The coordinator's answer to a :class:`JobCommand`: the jobs it is about, each a JSON
    object of the job's record (docs/architecture.md, "Jobs"); one for every command but
    ``list``, which gives every job (without their ground truths), oldest first."""

    jobs: list                                         # of dicts: the jobs' records
    TYPE = "job_reply"

    def encode(self) -> bytes:
        return encode({"type": self.TYPE, "jobs": list(self.jobs)})

    @classmethod
    def decode(cls, payload: bytes) -> "JobReply":
        f = decode(payload, cls.TYPE)
        return cls([dict(j.body) for j in f.list("jobs", max_len=1_000_000)])


MESSAGE_TYPES = {m.TYPE: m for m in (FrameMessage, Detections2D, Detections3D, FusedDetections, MapUpdate, MapSnapshot,
                                     Control, Owned, ErrorReply, SourceRequest, SourceStatus, FrameError, JobCommand, JobReply)}

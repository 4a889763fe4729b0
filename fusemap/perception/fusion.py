"""Fusion of the two branches for one frame, as the paper describes, for every pipeline mode.

- ``3d``: the 3D branch's proposals; ``2d``: the 2D instances rectified by Algorithm 1
  (:mod:`fusemap.perception.rectify`); ``depthseg+2d``: RVSU's baseline.
- **Matching** (``fused``): a 3D proposal and a rectified 2D proposal with 3D IoU above
  ``propsel_iou`` (0.5), or whose 2D box lies within the 3D one, are one object, whatever their
  labels; its label distribution is the normalised product of both, and the **size rule** on that label picks the geometry: the 3D
  proposal's, but the 2D one's for a thin small class (``fusemap.types.classes.THIN_CLASSES``:
  a book, a phone, a clock, which depth segmentation cannot cut from what they lie against;
  the paper takes 2D geometry for every small class) (:func:`fuse_branches`). A 2D
  proposal without a 3D partner keeps its rectified geometry, whatever its size.
- **Proposal selection** (``fused+propsel``): a 3D proposal no 2D proposal confirms is dropped
  (``unconfirmed="drop"``, the paper's rule) or down-weighted (``"downweight"``, the default,
  chosen on the validation split).
- **3D NMS** over the result (class-agnostic, ``nms_iou``).

All cuboids are :class:`fusemap.types.Cuboids`, axis-aligned in the map frame.
"""

from __future__ import annotations

import math

import time
from dataclasses import dataclass, fields

import numpy as np

from fusemap.ops.geometry import cuboid_volume, intersection_volume, iou_matrix, nms_3d
from fusemap.perception.depthseg import DepthSegmentation, segment_depth
from fusemap.perception.keyframes import KeyframeGate
from fusemap.perception.modes import BRANCHES, MODES, selects_proposals
from fusemap.perception.rectify import depthseg_labelled, rectify_instances
from fusemap.types import CLASS_LIST, GEOMETRY_FROM_3D, Cuboids, Instances2D, top_labels

TAKES_3D = np.array([c in GEOMETRY_FROM_3D for c in CLASS_LIST])    # the size rule, by class index
VIEW_STEP = 4           # the mapper gets every 4th depth pixel of a frame to count its misses


@dataclass
class FusionSettings:
    mode: str = "fused+propsel"
    propsel_iou: float = 0.5
    unconfirmed: str = "downweight"    # or "drop" (the paper's rule); chosen on the validation split, see docs/benchmarks.md
    downweight: float = 0.5
    nms_iou: float = 0.4
    min_points: int = 20               # Algorithm 1 needs at least this many object points
    trim_percentile: float = 2.0       # per-axis trimming of the rectified points
    min_score: float = 0.05
    # the keyframe policy (fusemap.perception.keyframes; 0 turns each off: every frame is mapped)
    keyframe_translation: float = 0.0  # metres the camera moves from the last mapped frame's pose that make a keyframe
    keyframe_rotation: float = 0.0     # degrees it turns likewise
    keyframe_interval: float = 0.0     # seconds after the last mapped frame's stamp that make one anyway
    max_lag: float = 0.0               # seconds a frame may wait in fusion before it is skipped (a live job's bound)

    def keyframe_gate(self) -> KeyframeGate:
        """A new gate of this policy, for one stream of frames."""
        return KeyframeGate(self.keyframe_translation, self.keyframe_rotation, self.keyframe_interval)

    @classmethod
    def from_options(cls, options: dict) -> "FusionSettings":
        """Settings from a job's options; unknown keys or bad values raise ValueError naming them."""
        known = {f.name: f for f in fields(cls)}
        out = cls()
        for k, v in (options or {}).items():
            if k not in known:
                raise ValueError(f"unknown fusion option {k!r}; known: {sorted(known)}")
            want = type(getattr(out, k))
            if want is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if not isinstance(v, want) or isinstance(v, bool):
                raise ValueError(f"fusion option {k!r} must be a {want.__name__}, got {v!r}")
            setattr(out, k, v)
        if out.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {out.mode!r}")
        if out.unconfirmed not in ("drop", "downweight"):
            raise ValueError("fusion option 'unconfirmed' must be 'drop' or 'downweight'")
        for k, (lo, lo_open, hi, hi_open) in RANGES.items():
            v = getattr(out, k)
            if not (math.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)):
                raise ValueError(f"fusion option {k!r} must be a number in {'(' if lo_open else '['}{lo:g}, "
                                 f"{hi:g}{')' if hi_open else ']'}, got {v!r}")
        return out


# The ranges of the numeric settings: (low, low excluded, high, high excluded). The API's request
# model (services/api/schemas.py FusionOptions) states the same ranges in its OpenAPI document.
RANGES = {"propsel_iou": (0, True, 1, False), "downweight": (0, False, 1, False), "nms_iou": (0, True, 1, False),
          "min_points": (1, False, 1_000_000, False), "trim_percentile": (0, False, 50, True),
          "min_score": (0, False, 1, False), "keyframe_translation": (0, False, 100, False),
          "keyframe_rotation": (0, False, 180, False), "keyframe_interval": (0, False, 3600, False),
          "max_lag": (0, False, 60, False)}


INSIDE = 0.8            # a rectified box this much inside a 3D proposal's is a view of that object


def match_scores(proposals: Cuboids, rectified: Cuboids, iou_threshold: float) -> np.ndarray:
    """(P, R) how well each 3D proposal and rectified 2D proposal are one object: their 3D IoU,
    raised just above ``iou_threshold`` where the 2D box lies at least ``INSIDE`` within the 3D
    one (the 3D branch's box is the whole object, Algorithm 1's only its visible part)."""
    iou = iou_matrix(proposals.centroids, proposals.extents, rectified.centroids, rectified.extents)
    inter = intersection_volume(proposals.centroids, proposals.extents, rectified.centroids, rectified.extents)
    inside = inter / np.maximum(cuboid_volume(rectified.extents)[None, :], 1e-12)
    return np.where(inside >= INSIDE, np.maximum(iou, iou_threshold + 1e-6 + 0.5 * iou), iou)


def match_branches(proposals: Cuboids, rectified: Cuboids, iou_threshold: float) -> list[tuple[int, int]]:
    """One-to-one (3D, 2D) pairs of one object (:func:`match_scores` above the threshold),
    greedily best first. Classes play no part (the 3D branch's labels are often wrong; the
    pair's label comes from both distributions)."""
    if not len(proposals) or not len(rectified):
        return []
    score = match_scores(proposals, rectified, iou_threshold)
    pairs, used3, used2 = [], set(), set()
    for flat in np.argsort(-score, axis=None, kind="stable"):
        i, j = np.unravel_index(flat, score.shape)
        if score[i, j] <= iou_threshold:
            break
        if i in used3 or j in used2:
            continue
        pairs.append((int(i), int(j)))
        used3.add(i)
        used2.add(j)
    return pairs


def _merge_pairs(proposals: Cuboids, rectified: Cuboids, pairs: list[tuple[int, int]]) -> Cuboids:
    """One cuboid per matched pair: the label distribution is the normalised product of both
    (independent evidence: the chosen value on the validation split, over their mean), geometry
    (and points) by the size rule on that label, the better score, provenance ``both``."""
    if not pairs:
        return Cuboids.empty(proposals.class_list)
    i3, i2 = (np.array(ix, np.int64) for ix in zip(*pairs))
    w3, w2 = proposals.scores[i3].astype(np.float64), rectified.scores[i2].astype(np.float64)
    probs = np.clip(proposals.probs[i3].astype(np.float64), 1e-6, None) * np.clip(rectified.probs[i2].astype(np.float64), 1e-6, None)
    probs = probs / probs.sum(axis=1, keepdims=True)      # two independent classifiers' evidence
    take3 = TAKES_3D[top_labels(probs, proposals.class_list)]
    pick = lambda a, b: np.where(take3[:, None] if a.ndim == 2 else take3, a, b)  # noqa: E731
    points = [p3 if t else p2 for p3, p2, t in zip(proposals.points[i3], rectified.points[i2], take3)]
    return Cuboids(pick(proposals.centroids[i3], rectified.centroids[i2]), pick(proposals.extents[i3], rectified.extents[i2]),
                   probs, np.maximum(w3, w2), np.full(len(pairs), "both"),
                   pick(proposals.support[i3], rectified.support[i2]), proposals.class_list, points)


def fuse_branches(proposals: Cuboids, rectified: Cuboids, settings: FusionSettings, select: bool) -> Cuboids:
    """Both branches into one set of objects (modes ``fused`` and, with ``select``, ``fused+propsel``).

    A 3D proposal and a rectified 2D proposal with 3D IoU above ``propsel_iou`` are one object
    (:func:`_merge_pairs`). A 3D proposal no 2D proposal confirms is kept as it is (``fused``)
    or, under proposal selection, dropped (``unconfirmed="drop"``, the paper's rule) or
    down-weighted. A 2D proposal with no 3D partner keeps its rectified geometry, whatever
    its size.
    """
    pairs = match_branches(proposals, rectified, settings.propsel_iou)
    unmatched3 = np.setdiff1d(np.arange(len(proposals)), [i for i, _ in pairs])
    unmatched2 = np.setdiff1d(np.arange(len(rectified)), [j for _, j in pairs])
    lone3 = proposals[unmatched3]
    if select and settings.unconfirmed == "drop":
        lone3 = lone3[np.zeros(len(lone3), bool)]
    elif select:
        lone3.scores = (lone3.scores.astype(np.float64) * settings.downweight).astype(np.float32)
    lone2 = rectified[unmatched2]
    class_list = proposals.class_list if len(proposals) else rectified.class_list
    parts = [p for p in (_merge_pairs(proposals, rectified, pairs), lone3, lone2) if len(p)]
    return Cuboids.cat(parts) if parts else Cuboids.empty(class_list)


def nms(cuboids: Cuboids, iou: float) -> Cuboids:
    """Class-agnostic greedy 3D NMS, best score first."""
    if not len(cuboids):
        return cuboids
    return cuboids[nms_3d(cuboids.centroids, cuboids.extents, cuboids.scores, iou)]


def _rectify_on_grid(rectify, seg: DepthSegmentation, instances: Instances2D, settings: FusionSettings) -> Cuboids:
    """Algorithm 1 on a segmentation of the frame's every ``stride``-th pixel: the masks are
    taken on the same grid, ``min_points`` and the support count full-resolution pixels."""
    s = seg.stride
    h, w = seg.labels.shape
    masks = np.asarray(instances.masks, bool)[:, ::s, ::s]
    if masks.shape[1:] != (h, w):
        raise ValueError(f"masks of shape {instances.masks.shape[1:]} do not fit a {h}x{w} grid at stride {s}")
    grid = Instances2D(instances.boxes / s, masks, instances.probs, instances.scores, instances.class_list,
                       instances.model, instances.seconds)
    out = rectify(seg, grid, max(1, -(-settings.min_points // (s * s))), settings.trim_percentile)
    out.support = out.support * s * s
    return out


def fuse_frame(depth, K, T_map_cam, settings: FusionSettings, instances: Instances2D | None = None,
               proposals: Cuboids | None = None,
               segmentation: DepthSegmentation | None = None) -> tuple[Cuboids, dict]:
    """One frame's fused map-frame detections and the seconds each step took.

    ``instances``: the 2D branch's result, ``proposals``: the 3D branch's (None when the branch
    is absent or late: it contributes nothing). ``depth`` float32 metres. ``segmentation``: the
    frame's depth segmentation when one was already made (the 3D branch's, possibly on a work
    grid of ``segmentation.stride``); without it the frame is segmented here.
    """
    if instances is not None and not isinstance(instances, Instances2D):
        raise TypeError(f"instances must be Instances2D, got {type(instances).__name__}")
    if proposals is not None and not isinstance(proposals, Cuboids):
        raise TypeError(f"proposals must be Cuboids, got {type(proposals).__name__}")
    timings: dict[str, float] = {}
    mode = settings.mode
    rectified = Cuboids.empty()
    needs_seg = instances is not None and len(instances) and mode != "3d"
    if needs_seg and segmentation is None:
        t0 = time.perf_counter()
        segmentation = segment_depth(depth, K, T_map_cam)
        timings["depthseg"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if needs_seg:
        rectify = depthseg_labelled if mode == "depthseg+2d" else rectify_instances
        if segmentation.stride > 1:
            rectified = _rectify_on_grid(rectify, segmentation, instances, settings)
        else:
            rectified = rectify(segmentation, instances, settings.min_points, settings.trim_percentile)
    timings["rectify"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    proposals = proposals if proposals is not None else Cuboids.empty()
    if mode == "3d":
        out = proposals
    elif mode in ("2d", "depthseg+2d"):
        out = rectified
    else:
        out = fuse_branches(proposals, rectified, settings, select=selects_proposals(mode))
    out = out[out.scores >= settings.min_score] if len(out) else out
    out = nms(out, settings.nms_iou)
    timings["fuse"] = time.perf_counter() - t0
    return out, timings

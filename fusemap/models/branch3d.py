"""The 3D branch: cuboid proposals straight from a depth frame's point cloud.

Two methods behind one interface, :class:`Branch3D`:

* ``segments`` (the default): depth segmentation (:mod:`fusemap.perception.depthseg`, DepthSeg after
  Furrer et al. 2018) proposes one candidate per non-plane segment; the PointNet segment
  classifier (:mod:`fusemap.models.pointcls`) gives it a class distribution (background for
  segments that are no object) and its whole cuboid (the segment only shows the object's near
  side); greedy 3D NMS per class.
* ``votenet``: the VoteNet-lite detector (:mod:`fusemap.models.votenet`) on the frame's points
  less the floor, walls and ceiling; votes clustered in numpy; greedy 3D NMS per class.

Input contract of :meth:`Branch3D.predict`: ``depth`` (H, W) float32/float64 metres, or uint16
millimetres (the wire format), with 0 = no return; NaN, infinite and negative values are treated
as no return. An all-zero (or all-NaN) frame gives an empty :class:`fusemap.types.Cuboids` (provenance ``3d``). ``K`` a 3x3
pinhole matrix; ``T_map_cam`` a 4x4 rigid transform (a non-rigid one raises
:class:`fusemap.ops.geometry.GeometryError` naming ``T_map_cam``); ``rgb`` optional (H, W, 3)
uint8, checked and not used. Every bad input raises ``GeometryError`` (a ``ValueError``) naming
the argument. A missing model file or a file of the wrong kind raises
:class:`fusemap.models.onnx_runtime.ModelError` at construction.

Model files default to ``fusemap/models/weights/{pointcls,votenet}.onnx``; the ``model_path``
argument replaces them (the detector3d service passes its settings' model files). The floor height used for the models' height features is the
segmentation's floor when one is seen, else the last one seen by this instance, else
``default_floor_z`` (0: the FuseMap map frame has z = 0 on the floor).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusemap.models import pointcls
from fusemap.models.votenet import VoteNet
from fusemap.ops.geometry import GeometryError, check_intrinsics, check_pose, nms_3d, transform_points, voxel_downsample
from fusemap.perception.depthseg import NONE, DepthSegmentation, DepthSegParams, segment_depth, work_grid
from fusemap.perception.rectify import POINT_VOXEL
from fusemap.types import CLASS_LIST, LARGE_CLASSES, Cuboids, top_labels
from fusemap.types.units import depth_metres

WEIGHTS = Path(__file__).resolve().parent / "weights"
METHODS = ("segments", "votenet")
MIN_SCORE = {"segments": 0.95, "votenet": 0.05}     # each method's default (see Branch3D)
BG = CLASS_LIST.index("background")
LARGE_IDS = np.array([i for i, c in enumerate(CLASS_LIST) if c in LARGE_CLASSES])


def default_model_path(method: str) -> Path:
    """The committed model file of a method."""
    return WEIGHTS / ("pointcls.onnx" if method == "segments" else "votenet.onnx")


def check_depth(depth) -> np.ndarray:
    """Depth as float32 metres with 0 for no return (NaN, inf, negative -> 0)."""
    d = np.asarray(depth)
    if d.ndim != 2:
        raise GeometryError(f"depth must be an (H, W) image, got shape {d.shape}")
    if d.dtype != np.uint16 and d.dtype.kind != "f":
        raise GeometryError(f"depth must be float metres or uint16 millimetres, got dtype {d.dtype}")
    if d.shape[0] < 16 or d.shape[1] < 16:
        raise GeometryError(f"depth must be at least 16x16 pixels, got {d.shape}")
    return depth_metres(d)


def class_nms(centroids, extents, scores, labels, iou: float) -> np.ndarray:
    """Greedy 3D NMS within each class; indices kept, best score first."""
    keep = []
    for lab in np.unique(labels):
        idx = np.nonzero(labels == lab)[0]
        keep.extend(idx[nms_3d(centroids[idx], extents[idx], scores[idx], iou)])
    keep = np.asarray(keep, np.int64)
    return keep[np.argsort(-scores[keep], kind="stable")] if len(keep) else keep


class Branch3D:
    """Cuboid proposals of one depth frame, map frame, over :data:`fusemap.types.classes.CLASS_LIST`.

    ``min_score``: proposals below it are dropped (score = 1 - p(background) for ``segments``,
    the best class probability for ``votenet``; None: the method's default, :data:`MIN_SCORE`:
    0.95 for ``segments``, chosen on the validation split over 0.9-0.97 on three layout seeds,
    and chosen again for the classifier retrained on six layouts (0.9 and 0.97 no better), see
    docs/benchmarks.md); ``nms_iou``: 3D IoU above which a proposal of
    the same class with a lower score is suppressed; ``min_points``: smallest segment
    classified; ``amodal``: use the classifier's whole-object box (True), the visible points'
    bounding box (False), or the whole-object box for proposals of a large class only
    (``"large"``); ``work_width``: frames wider than this are subsampled by an integer stride
    to at most this width before segmentation (the models were trained at 320x240, and the
    depth segmentation's pixel parameters were chosen there; None: full resolution).
    ``support`` is counted in full-resolution pixels (subsampled points x stride^2).
    """

    def __init__(self, method: str = "segments", threads: int = 1, model_path=None,
                 seg_params: DepthSegParams | None = None, min_score: float | None = None, nms_iou: float = 0.15,
                 min_points: int = 30, amodal: bool | str = "large", default_floor_z: float = 0.0,
                 work_width: int | None = 320):
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        self.method = method
        self.seg_params = seg_params or DepthSegParams()
        self.min_score = MIN_SCORE[method] if min_score is None else float(min_score)
        self.nms_iou, self.min_points, self.amodal = nms_iou, min_points, amodal
        self.model_path = Path(model_path) if model_path is not None else default_model_path(method)
        if method == "segments":
            self.model = pointcls.PointClassifier(self.model_path, threads)
        else:
            self.model = VoteNet(self.model_path, threads)
        self.default_floor_z = float(default_floor_z)
        self.work_width = work_width
        self._floor_z: float | None = None

    def _floor(self, seg) -> float:
        if seg.floor_height is not None:
            self._floor_z = seg.floor_height
        return self._floor_z if self._floor_z is not None else self.default_floor_z

    def predict(self, depth, K, T_map_cam, rgb=None) -> Cuboids:
        """The frame's cuboid proposals (see :meth:`detect`, which also gives its segmentation)."""
        return self.detect(depth, K, T_map_cam, rgb)[0]

    def detect(self, depth, K, T_map_cam, rgb=None) -> tuple[Cuboids, DepthSegmentation]:
        """The frame's cuboid proposals and the depth segmentation they came from, at the work
        grid's stride (``seg.stride``): Algorithm 1 in the fusion reuses it rather than
        segmenting the frame again. An all-zero frame gives no proposals and an empty
        segmentation."""
        d = check_depth(depth)
        K = check_intrinsics(K)
        T = check_pose(T_map_cam, "T_map_cam")
        if rgb is not None:
            rgb = np.asarray(rgb)
            if rgb.shape != d.shape + (3,) or rgb.dtype != np.uint8:
                raise GeometryError(f"rgb must be (H, W, 3) uint8 matching depth {d.shape}, got {rgb.shape} {rgb.dtype}")
        step = 1
        if self.work_width and d.shape[1] > self.work_width:
            step = int(np.ceil(d.shape[1] / self.work_width))
        if not (d > 0).any():
            grid, _ = work_grid(d, K, step)
            empty = DepthSegmentation.from_labels(np.zeros(grid.shape, np.int32), np.array([NONE], np.int8), d, K, T,
                                                  None, step)
            return Cuboids.empty(), empty
        d, K = work_grid(d, K, step)            # pixel (step*j, step*i) becomes (j, i)
        seg = segment_depth(d, K, T, self.seg_params)
        seg.stride = step
        floor_z = self._floor(seg)
        if self.method == "segments":
            out = self._segments(seg, floor_z, T)
        else:
            out = self._votenet(seg, floor_z, T)
        out.support = out.support * step * step
        return out, seg

    def _finish(self, c, e, probs, scores, support, points=None) -> Cuboids:
        """Proposals above ``min_score`` after per-class NMS; ``points`` (one (k, 3) map-frame
        array per proposal) are thinned to the wire's voxel grid."""
        ok = scores >= self.min_score
        c, e, probs, scores, support = c[ok], e[ok], probs[ok], scores[ok], support[ok]
        if not len(scores):
            return Cuboids.empty()
        keep = class_nms(c, e, scores, top_labels(probs), self.nms_iou)
        pts = None
        if points is not None:
            kept = np.flatnonzero(ok)[keep]
            pts = [voxel_downsample(points[i], POINT_VOXEL) for i in kept]
        return Cuboids(c[keep], e[keep], probs[keep], scores[keep], np.full(len(keep), "3d"), support[keep], CLASS_LIST,
                       pts)

    def _segments(self, seg, floor_z, T) -> Cuboids:
        labels = seg.object_labels
        counts = seg.counts()
        labels = labels[counts[labels] >= self.min_points]
        if not len(labels):
            return Cuboids.empty()
        sets = [seg.points(int(lab)) for lab in labels]
        pts, feats, cen, ext, sc = pointcls.segment_inputs(sets, floor_z, T[:3, 3])
        probs, box = self.model(pts, feats)
        c, e = cen, ext
        if self.amodal:
            ca, ea = pointcls.decode_boxes(box, cen, ext, sc)
            use = np.ones(len(c), bool)
            if self.amodal == "large":
                use = np.isin(top_labels(probs), LARGE_IDS)
            c, e = np.where(use[:, None], ca, c), np.where(use[:, None], ea, e)
        scores = 1.0 - probs[:, BG]
        return self._finish(c, e, probs, scores, counts[labels], sets)

    def _votenet(self, seg, floor_z, T) -> Cuboids:
        keep = seg.valid & ~seg.plane_mask
        P = transform_points(T, seg.points_cam[keep].astype(np.float64))
        c, e, probs, scores, _ = self.model.detect(P, floor_z, T[:3, 3])
        if not len(scores):
            return Cuboids.empty()
        lo, hi = c - e / 2, c + e / 2
        support = np.array([int(np.all((P >= l) & (P <= h), axis=1).sum()) for l, h in zip(lo, hi)], np.int64)
        return self._finish(c, e, probs, scores, support)

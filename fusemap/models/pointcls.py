"""The segment classifier: a PointNet that labels each depth segment and fits its whole box.

Input per segment (numpy pre-processing, :func:`segment_inputs`, shared with training):

* ``points`` (B, 256, 4) float32: 256 of the segment's map-frame points (sampled without
  replacement, or repeated when fewer), centred on the segment's bounding-box centre and divided
  by its radius (channels 0-2), plus each point's height above the floor in metres (channel 3);
* ``feats`` (B, 8) float32: horizontal extent (larger, smaller), vertical extent, bottom and top
  height above the floor, log point count, log radius, distance from the camera (metres).

Outputs: ``logits`` (B, 31) over :data:`fusemap.types.classes.CLASS_LIST` (background last: a segment
that is no object of the list, e.g. a cabinet, a shelf or a piece of wall) and ``box`` (B, 6):
the object's whole (amodal) axis-aligned cuboid relative to the segment's visible one, centre
offset in units of ``max(radius, 0.05 m)`` and log extent ratio (extents floored at 1 cm); see
:func:`decode_boxes`. The network: shared per-point MLP 4-32-64-128, max pool, concatenated
with an MLP 8-32 of the features, then 160-128-128 and the two heads.
"""

from __future__ import annotations

import numpy as np

from fusemap.models.onnx_runtime import ModelError, load_session

N_POINTS = 256
N_FEATS = 8
MIN_SCALE = 0.05
MIN_EXTENT = 0.01


def segment_geometry(points: np.ndarray):
    """Box centre, extent and radius of a segment's (N, 3) map-frame points."""
    lo, hi = points.min(0), points.max(0)
    c = (lo + hi) / 2
    e = hi - lo
    r = float(np.sqrt(((points - c) ** 2).sum(1).max()))
    return c, e, max(r, 1e-3)


def segment_inputs(point_sets, floor_z: float, cam_xyz, rng=None):
    """Network inputs for a list of (N_i, 3) map-frame point sets (each N_i >= 1).

    Returns ``points`` (B, 256, 4), ``feats`` (B, 8), and the visible boxes ``centres`` (B, 3),
    ``extents`` (B, 3), ``scales`` (B,) that :func:`decode_boxes` needs.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    B = len(point_sets)
    pts = np.zeros((B, N_POINTS, 4), np.float32)
    feats = np.zeros((B, N_FEATS), np.float32)
    centres = np.zeros((B, 3))
    extents = np.zeros((B, 3))
    scales = np.zeros(B)
    cam = np.asarray(cam_xyz, np.float64)
    for i, P in enumerate(point_sets):
        P = np.asarray(P, np.float64)
        n = len(P)
        idx = rng.choice(n, N_POINTS, replace=n < N_POINTS) if n != N_POINTS else np.arange(n)
        S = P[idx]
        c, e, r = segment_geometry(P)
        pts[i, :, :3] = (S - c) / r
        pts[i, :, 3] = S[:, 2] - floor_z
        exy = np.sort(e[:2])
        feats[i] = [exy[1], exy[0], e[2], c[2] - e[2] / 2 - floor_z, c[2] + e[2] / 2 - floor_z,
                    np.log(n), np.log(r), float(np.linalg.norm(c - cam))]
        centres[i], extents[i], scales[i] = c, e, r
    return pts, feats, centres, extents, scales


def encode_boxes(gt_c, gt_e, centres, extents, scales) -> np.ndarray:
    """Training targets of the ``box`` head (inverse of :func:`decode_boxes`)."""
    s = np.maximum(scales, MIN_SCALE)[:, None]
    return np.concatenate([(gt_c - centres) / s,
                           np.log(np.maximum(gt_e, MIN_EXTENT) / np.maximum(extents, MIN_EXTENT))], 1).astype(np.float32)


def decode_boxes(box, centres, extents, scales):
    """Map-frame centroids and extents from the ``box`` head's output."""
    box = np.asarray(box, np.float64)
    s = np.maximum(scales, MIN_SCALE)[:, None]
    c = centres + box[:, :3] * s
    e = np.maximum(extents, MIN_EXTENT) * np.exp(np.clip(box[:, 3:], -3, 3))
    return c, e


def softmax(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    x = x - x.max(axis=1, keepdims=True)
    e = np.exp(x)
    return e / e.sum(axis=1, keepdims=True)


class PointClassifier:
    """The ONNX segment classifier behind ``Branch3D(method="segments")``."""

    INPUTS = {"points": 3, "feats": 2}

    def __init__(self, path, threads: int = 1, batch: int = 64):
        self.path = path
        self.session = load_session(path, threads, self.INPUTS)
        outs = {o.name for o in self.session.get_outputs()}
        if not {"logits", "box"} <= outs:
            raise ModelError(path, f"wrong kind of model: outputs {sorted(outs)}, expected logits and box")
        self.batch = batch

    def __call__(self, points: np.ndarray, feats: np.ndarray):
        """(probs (B, 31) float64, box (B, 6)) for pre-processed inputs."""
        B = len(points)
        if B == 0:
            return np.zeros((0, 31)), np.zeros((0, 6))
        logits, boxes = [], []
        for i in range(0, B, self.batch):
            lo, bo = self.session.run(["logits", "box"], {"points": points[i:i + self.batch].astype(np.float32),
                                                          "feats": feats[i:i + self.batch].astype(np.float32)})
            logits.append(lo)
            boxes.append(bo)
        return softmax(np.concatenate(logits)), np.concatenate(boxes).astype(np.float64)

"""Per-frame 3D mAP of the 3D branch on a split of the synthetic world.

Frames: ``frames_per_scene`` frames evenly along each scene's trajectory (layout seed 0, by
day: depth does not depend on the time of day), rendered at ``size``. Per-frame ground truth:
every ground-truth object with at least ``min_visible`` pixels with a depth return in that
frame (``min_visible`` is given for 320x240 and scaled with the image area), with its *full*
ground-truth cuboid (the amodal box, as BenchBot's map has it, not the visible part).
Detections: each proposal with its most probable non-background class and its score. 3D mAP
at IoU 0.25 and 0.5 is :func:`fusemap.eval.mean_average_precision` over all classes, and again
over the small and the large classes of :mod:`fusemap.types.classes` apart (ground truth and
detections of the other group left out). ``ms_per_frame`` is the mean wall time of
``Branch3D.predict`` (segmentation included, rendering not).
"""

from __future__ import annotations

import time

import numpy as np

from fusemap.eval import Detection, GroundTruthBox, mean_average_precision
from fusemap.models.branch3d import Branch3D
from fusemap.sim.dataset import sample_frames
from fusemap.types.classes import LARGE_CLASSES, SMALL_CLASSES

MIN_VISIBLE = 100


def frame_ground_truth(frame, gt_objects, min_visible: int = MIN_VISIBLE) -> list[GroundTruthBox]:
    H, W = frame.depth.shape
    need = max(1, int(round(min_visible * H * W / (320 * 240))))
    inst = frame.instance[frame.depth > 0]
    counts = np.bincount(inst.astype(np.int64).ravel(), minlength=1)
    out = []
    for o in gt_objects:
        if o["id"] < len(counts) and counts[o["id"]] >= need:
            out.append(GroundTruthBox(tuple(o["centroid"]), tuple(o["extent"]), o["class"]))
    return out


def detections(props) -> list[Detection]:
    labels = props.labels
    return [Detection(tuple(map(float, props.centroids[i])), tuple(map(float, props.extents[i])),
                      props.class_list[labels[i]], float(props.scores[i])) for i in range(len(props))]


def scores(dets, gts) -> dict:
    out = {}
    for group, classes in (("all", None), ("small", SMALL_CLASSES), ("large", LARGE_CLASSES)):
        d = [[x for x in f if classes is None or x.label in classes] for f in dets]
        g = [[x for x in f if classes is None or x.label in classes] for f in gts]
        m = mean_average_precision(d, g, (0.25, 0.5))
        out[group] = {"mAP@0.25": round(m[0.25]["mAP"], 4), "mAP@0.5": round(m[0.5]["mAP"], 4),
                      "mAR@0.25": round(m[0.25]["mAR"], 4), "classes": len(m[0.25]["per_class"])}
    return out


def evaluate(methods=("segments", "votenet"), split: str = "test", frames_per_scene: int = 10,
             size=(320, 240), threads: int = 1, min_visible: int = MIN_VISIBLE, branch_kwargs=None,
             progress=None) -> dict:
    """Scores of each method on the same frames: ``{method: {all|small|large: {...},
    ms_per_frame, frames, detections}}`` plus ``frames`` and ``gt_boxes``."""
    branches = {m: Branch3D(m, threads=threads, **(branch_kwargs or {}).get(m, {})) for m in methods}
    dets = {m: [] for m in methods}
    secs = {m: 0.0 for m in methods}
    gts = []
    gt_cache = {}
    n = 0
    for sf in sample_frames(split, frames_per_scene, tuple(size), times=("day",), seeds=(0,)):
        if sf.scene not in gt_cache:
            gt_cache[sf.scene] = sf.world.ground_truth()["objects"]
        f = sf.frame
        gts.append(frame_ground_truth(f, gt_cache[sf.scene], min_visible))
        for m, b in branches.items():
            t = time.perf_counter()
            p = b.predict(f.depth, f.K, f.T_map_cam)
            secs[m] += time.perf_counter() - t
            dets[m].append(detections(p))
        n += 1
        if progress:
            progress(n)
    out = {"split": split, "frames": n, "size": f"{size[0]}x{size[1]}", "gt_boxes": sum(map(len, gts)),
           "min_visible_pixels": min_visible, "methods": {}}
    for m in methods:
        r = scores(dets[m], gts)
        r["ms_per_frame"] = round(1000 * secs[m] / max(n, 1), 1)
        r["detections"] = sum(map(len, dets[m]))
        out["methods"][m] = r
    return out


def format_table(res: dict) -> str:
    lines = [f"3D branch, per-frame 3D mAP on the {res['split']} split: {res['frames']} frames at {res['size']}, "
             f"{res['gt_boxes']} ground-truth boxes (objects with >= {res['min_visible_pixels']} visible depth pixels, "
             f"full cuboids)",
             f"{'method':<10} {'mAP@.25':>8} {'mAP@.5':>8} {'small@.25':>10} {'small@.5':>9} {'large@.25':>10} "
             f"{'large@.5':>9} {'ms/frame':>9}"]
    for m, r in res["methods"].items():
        lines.append(f"{m:<10} {r['all']['mAP@0.25']:>8.3f} {r['all']['mAP@0.5']:>8.3f} {r['small']['mAP@0.25']:>10.3f} "
                     f"{r['small']['mAP@0.5']:>9.3f} {r['large']['mAP@0.25']:>10.3f} {r['large']['mAP@0.5']:>9.3f} "
                     f"{r['ms_per_frame']:>9.1f}")
    return "\n".join(lines)

"""Mask AP of the 2D model on a split of the synthetic world, by day and night and by size group.

Frames: ``sample_frames(split, frames_per_scene, (320, 240), times=("day", "night"), seeds=(0,))``
(val and test use layout seed 0, the scenes as ``fusemap sim generate`` writes them). Ground
truth: ``fusemap.eval.mask_ap.gt_from_frame`` (instance regions of >= 20 px). Detections are
labelled with their most probable non-background class and scored with their score. Timing is
the mean wall time of ``Instance2DModel.predict`` (input checks, onnxruntime, post-processing)
per frame with the session's thread count, after one warm-up frame.
"""

from __future__ import annotations

import time

import numpy as np

from fusemap.eval.mask_ap import MaskAP, gt_from_frame
from fusemap.models.instance2d import Instance2DModel
from fusemap.sim.dataset import sample_frames
from fusemap.types.classes import CLASS_IDS, CLASS_LIST, LARGE_CLASSES, SMALL_CLASSES

MIN_GT_PIXELS = 20
SMALL_IDS = sorted(CLASS_IDS[c] for c in SMALL_CLASSES)
LARGE_IDS = sorted(CLASS_IDS[c] for c in LARGE_CLASSES)


def render_eval_frames(split: str, frames_per_scene: int, size=(320, 240), times=("day", "night")) -> list[dict]:
    out = []
    for sf in sample_frames(split, frames_per_scene, size, times=times, seeds=(0,)):
        f = sf.frame
        out.append({"scene": sf.scene, "time": sf.time_of_day, "index": sf.index, "rgb": f.rgb,
                    "depth": f.depth, "instance": f.instance, "semantic": f.semantic})
    return out


def evaluate_frames(model, frames: list[dict], center_threshold=None, threads: int = 1,
                    foreground_threshold=None) -> dict:
    """Mask AP and timing of ``model`` (an ``Instance2DModel``, one wrapped in
    :class:`fusemap.models.scaled.ScaledInput`, or a path to one) on ``frames``."""
    if not hasattr(model, "predict"):
        model = Instance2DModel(model, threads=threads, center_threshold=center_threshold,
                                foreground_threshold=foreground_threshold)
    else:
        if center_threshold is not None:
            model.center_threshold = float(center_threshold)
        if foreground_threshold is not None:
            model.foreground_threshold = float(foreground_threshold)
    bg = CLASS_LIST.index("background")
    acc = {t: MaskAP(len(CLASS_LIST)) for t in ("day", "night")}
    times, n_det = [], 0
    if frames:
        model.predict(frames[0]["rgb"], frames[0]["depth"])        # warm-up
    for fr in frames:
        t0 = time.perf_counter()
        det = model.predict(fr["rgb"], fr["depth"])
        times.append(time.perf_counter() - t0)
        n_det += len(det)
        gm, gl = gt_from_frame(fr["instance"], fr["semantic"], bg, MIN_GT_PIXELS)
        acc[fr["time"]].add(gm, gl, det.masks, det.labels, det.scores)
    res = {"frames": len(frames), "detections": n_det, "center_threshold": model.center_threshold,
           "foreground_threshold": model.foreground_threshold,
           "ms_per_frame": 1000.0 * float(np.mean(times)) if times else None,
           "threads": model.threads}
    for t, a in acc.items():
        res[t] = a.summary() | {"small": a.summary(SMALL_IDS), "large": a.summary(LARGE_IDS),
                                "frames": sum(1 for f in frames if f["time"] == t)}
    return res


def _f(v):
    return "  n/a" if v is None else f"{v:.3f}"


def format_results(r: dict) -> str:
    lines = ["| time | frames | AP50 | AP50:95 | small AP50 | small AP50:95 | large AP50 | large AP50:95 |",
             "|---|---|---|---|---|---|---|---|"]
    for t in ("day", "night"):
        d = r[t]
        lines.append(f"| {t} | {d['frames']} | {_f(d['AP50'])} | {_f(d['AP50:95'])} | {_f(d['small']['AP50'])} | "
                     f"{_f(d['small']['AP50:95'])} | {_f(d['large']['AP50'])} | {_f(d['large']['AP50:95'])} |")
    ms = r.get("ms_per_frame")
    lines.append("")
    if ms is not None:
        lines.append(f"{ms:.1f} ms per frame ({r['threads']} thread(s), 320x240, predict() end to end); "
                     f"centre threshold {r['center_threshold']}; {r['detections']} detections on {r['frames']} frames")
    return "\n".join(lines)

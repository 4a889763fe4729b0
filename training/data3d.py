"""Training data of the 3D branch, rendered from the synthetic world and cached under data/.

One pass renders depth frames of a split (depth does not depend on the time of day, so only day
frames are rendered), segments each with :func:`fusemap.perception.depthseg.segment_depth` and derives

* the segment classifier's samples (:func:`fusemap.models.pointcls.segment_inputs`): each
  object segment labelled with the ground-truth instance holding the majority of its pixels,
  when that instance holds at least ``PURITY`` of them (otherwise, or for instance 0 = walls,
  background furniture: ``background``), with the instance's full ground-truth cuboid;
* VoteNet's samples (:func:`fusemap.models.votenet.prepare_inputs`): per seed, its pixel's
  instance, that instance's class, centre and extent (objectness 0 for instance 0).

Both caches are written as .npz files named by split, seeds and frame count, so the second
training script reuses what the first one rendered.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from fusemap.types.classes import CLASS_IDS
from fusemap.perception.depthseg import segment_depth
from fusemap.models import pointcls, votenet
from fusemap.sim.dataset import sample_frames

DATA = Path("data")
PURITY = 0.5
SIZE = (320, 240)
TRAIN = dict(split="train", seeds=(0, 1, 2), frames=20)
# the segment classifier trains on twice the layouts (its training is minutes; VoteNet keeps TRAIN)
SEGMENTS_TRAIN = dict(split="train", seeds=(0, 1, 2, 3, 4, 5), frames=20)
VAL = dict(split="val", seeds=(0,), frames=12)
# ... and on three more layouts through a Kinect's look with clutter (fusemap.sim.sensor, clutter)
SEGMENTS_KINECT = dict(split="train", seeds=(6, 7, 8), frames=20, sensor="kinect", clutter=True)


def cache_path(split, seeds, frames, sensor="render", clutter=False) -> Path:
    kind = (f"_{sensor}" if sensor != "render" else "") + ("_clutter" if clutter else "")
    return DATA / f"train3d_{split}_s{''.join(map(str, seeds))}_f{frames}_{SIZE[0]}x{SIZE[1]}{kind}_v1.npz"


def frame_samples(frame, gt_by_id: dict, rng):
    """(segment samples dict, vote samples dict) of one rendered frame."""
    T = frame.T_map_cam
    seg = segment_depth(frame.depth, frame.K, T)
    floor_z = seg.floor_height if seg.floor_height is not None else 0.0
    cam = T[:3, 3]
    inst = frame.instance.astype(np.int64).ravel()
    # segments
    sets, labels, gtc, gte = [], [], [], []
    for lab in seg.object_labels:
        pix = seg.pixel_indices(lab)
        ids = inst[pix]
        bc = np.bincount(ids)
        best = int(bc.argmax())
        if best > 0 and bc[best] >= PURITY * len(ids) and best in gt_by_id:
            cls, c, e = gt_by_id[best]
        else:
            cls, c, e = CLASS_IDS["background"], np.zeros(3), np.zeros(3)
        sets.append(seg.points(lab))
        labels.append(cls)
        gtc.append(c)
        gte.append(e)
    segs = None
    if sets:
        pts, feats, cen, ext, sc = pointcls.segment_inputs(sets, floor_z, cam, rng)
        box = pointcls.encode_boxes(np.array(gtc), np.array(gte), cen, ext, sc)
        segs = dict(points=pts, feats=feats, label=np.array(labels, np.int64), box=box,
                    has_box=np.array(labels) != CLASS_IDS["background"])
    # votes
    keep = seg.valid.ravel() & ~seg.plane_mask.ravel()
    P = seg.points_cam.reshape(-1, 3)[keep].astype(np.float64)
    P = P @ T[:3, :3].T + T[:3, 3]
    votes = None
    if len(P) >= 8:
        inputs, S, src = votenet.prepare_inputs(P, floor_z, cam, rng)
        sid = inst[np.nonzero(keep)[0][src]]
        M = len(S)
        tgt = np.zeros((votenet.N_SEEDS, 8), np.float32)   # obj, cls, vote(3), extent(3)
        tgt[:, 1] = -1
        for j in range(M):
            g = gt_by_id.get(int(sid[j]))
            if g is not None:
                tgt[j, 0] = 1
                tgt[j, 1] = g[0]
                tgt[j, 2:5] = g[1] - S[j]
                tgt[j, 5:8] = g[2]
        valid = np.zeros(votenet.N_SEEDS, bool)
        valid[:M] = True
        votes = dict(group1=inputs["group1"][0].astype(np.float16), group2=inputs["group2"][0].astype(np.float16),
                     seeds=inputs["seeds"][0], target=tgt, seed_valid=valid)
    return segs, votes


def build(split, seeds, frames, sensor="render", clutter=False):
    t0 = time.time()
    seg_parts, vote_parts = [], []
    rng = np.random.default_rng(12345)
    n = 0
    gt_cache = {}
    for sf in sample_frames(split, frames, SIZE, times=("day",), seeds=seeds, sensor=sensor, clutter=clutter):
        key = (sf.scene, sf.seed)
        if key not in gt_cache:
            gt_cache[key] = {o["id"]: (CLASS_IDS[o["class"]], np.array(o["centroid"]), np.array(o["extent"]))
                             for o in sf.world.ground_truth()["objects"]}
        s, v = frame_samples(sf.frame, gt_cache[key], rng)
        if s is not None:
            s["frame"] = np.full(len(s["label"]), n)
            seg_parts.append(s)
        if v is not None:
            vote_parts.append(v)
        n += 1
        if n % 50 == 0:
            print(f"  {split}: {n} frames rendered and segmented, {time.time() - t0:.0f} s", file=sys.stderr)
    segs = {f"seg_{k}": np.concatenate([p[k] for p in seg_parts]) for k in seg_parts[0]}
    votes = {f"vote_{k}": np.stack([p[k] for p in vote_parts]) for k in vote_parts[0]}
    return {**segs, **votes, "n_frames": np.array(n), "seconds": np.array(time.time() - t0)}


def load(split, seeds, frames, sensor="render", clutter=False) -> dict:
    p = cache_path(split, seeds, frames, sensor, clutter)
    if not p.exists():
        print(f"rendering {split} frames for the 3D branch into {p}", file=sys.stderr)
        data = build(split, seeds, frames, sensor, clutter)
        DATA.mkdir(exist_ok=True)
        tmp = p.with_suffix(".tmp.npz")
        np.savez(tmp, **data)
        tmp.rename(p)
    with np.load(p) as z:
        return {k: z[k] for k in z.files}


def sha256(path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def export_onnx(model, args: tuple, path, input_names, output_names, dynamic_batch=True):
    """Export with torch's TorchScript-based exporter (batch dimension dynamic), check it loads."""
    import torch

    model.eval()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dyn = {n: {0: "batch"} for n in list(input_names) + list(output_names)} if dynamic_batch else None
    torch.onnx.export(model, args, str(path), input_names=list(input_names), output_names=list(output_names),
                      dynamic_axes=dyn, opset_version=17, dynamo=False)
    import onnx

    onnx.checker.check_model(onnx.load(str(path)))
    return path

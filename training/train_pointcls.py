"""Train the segment classifier (fusemap.models.pointcls) and export it to ONNX.

    .venv/bin/python -m training.train_pointcls --out fusemap/models/weights/pointcls.onnx

Data: depth segments of the train split (variations 1-3, layout seeds 0-5, 20 frames per scene
and seed at 320x240; training/data3d.py renders and caches them under data/). Validation
(variation 4) is only reported. Fixed seeds; one CPU thread. Writes the ONNX file and its model
card (the .md beside it).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from fusemap.types.classes import CLASS_IDS, CLASS_LIST
from fusemap.models import pointcls
from training import data3d

BG = CLASS_IDS["background"]
TRAIN_POINTS = 128   # a random half of the 256 points per step (augmentation, and 2x faster)


def mlp(*ch, last_act=True):
    layers = []
    for i in range(len(ch) - 1):
        layers.append(nn.Linear(ch[i], ch[i + 1]))
        if i < len(ch) - 2 or last_act:
            layers += [nn.LayerNorm(ch[i + 1]), nn.ReLU()]
    return nn.Sequential(*layers)


class PointNetCls(nn.Module):
    def __init__(self, n_classes=len(CLASS_LIST)):
        super().__init__()
        self.point = mlp(4, 32, 64, 128)
        self.feat = mlp(pointcls.N_FEATS, 32)
        self.head = mlp(160, 128, 128)
        self.cls = nn.Linear(128, n_classes)
        self.box = nn.Linear(128, 6)
        self.register_buffer("fmean", torch.zeros(pointcls.N_FEATS))
        self.register_buffer("fstd", torch.ones(pointcls.N_FEATS))

    def forward(self, points, feats):
        g = self.point(points).max(dim=1).values
        f = self.feat((feats - self.fmean) / self.fstd)
        h = self.head(torch.cat([g, f], 1))
        return self.cls(h), self.box(h)


def augment(pts, box, rng):
    """Random 90-degree turns and mirror about z (boxes stay axis-aligned)."""
    pts, box = pts.clone(), box.clone()
    k = int(rng.integers(4))
    for _ in range(k):
        x, y = pts[..., 0].clone(), pts[..., 1].clone()
        pts[..., 0], pts[..., 1] = -y, x
        bx, by = box[:, 0].clone(), box[:, 1].clone()
        box[:, 0], box[:, 1] = -by, bx
        ex, ey = box[:, 3].clone(), box[:, 4].clone()
        box[:, 3], box[:, 4] = ey, ex
    if rng.random() < 0.5:
        pts[..., 0] = -pts[..., 0]
        box[:, 0] = -box[:, 0]
    return pts, box


def evaluate(model, d):
    model.eval()
    with torch.no_grad():
        lo, bo = model(torch.from_numpy(d["seg_points"]), torch.from_numpy(d["seg_feats"]))
    pred = lo.argmax(1).numpy()
    y = d["seg_label"]
    obj = y != BG
    hb = d["seg_has_box"]
    return {"accuracy": float((pred == y).mean()),
            "object_accuracy": float((pred[obj] == y[obj]).mean()) if obj.any() else 0.0,
            "background_recall": float((pred[~obj] == BG).mean()) if (~obj).any() else 0.0,
            "box_l1": float(np.abs(bo.numpy()[hb] - d["seg_box"][hb]).mean()) if hb.any() else 0.0,
            "segments": int(len(y)), "object_segments": int(obj.sum())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="fusemap/models/weights/pointcls.onnx")
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kinect", type=int, default=0,
                    help="also train on data3d.SEGMENTS_KINECT: three more layouts through a Kinect's look with clutter (1) or not (0)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    tr = data3d.load(**data3d.SEGMENTS_TRAIN)
    if args.kinect:
        extra = data3d.load(**data3d.SEGMENTS_KINECT)
        tr = {**{k: np.concatenate([tr[k], extra[k]]) for k in tr if k.startswith("seg_")},
              "n_frames": tr["n_frames"] + extra["n_frames"], "seconds": tr["seconds"] + extra["seconds"]}
    va = data3d.load(**data3d.VAL)
    t_data = time.time() - t0
    X, Fe = torch.from_numpy(tr["seg_points"]), torch.from_numpy(tr["seg_feats"])
    Y, Bx, Hb = torch.from_numpy(tr["seg_label"]), torch.from_numpy(tr["seg_box"]), torch.from_numpy(tr["seg_has_box"])
    n = len(Y)
    model = PointNetCls()
    model.fmean.copy_(Fe.mean(0))
    model.fstd.copy_(Fe.std(0) + 1e-3)
    # background is most segments: weight classes by inverse square-root frequency
    freq = np.bincount(tr["seg_label"], minlength=len(CLASS_LIST)).astype(np.float64)
    w = np.where(freq > 0, 1 / np.sqrt(np.maximum(freq, 1)), 0)
    w = torch.tensor(w / (w[freq > 0] * freq[freq > 0]).sum() * freq.sum(), dtype=torch.float32)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    steps = args.epochs * ((n + args.batch - 1) // args.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 3e-3, total_steps=steps, pct_start=0.15)
    t1 = time.time()
    print(f"{n} train segments ({int((tr['seg_label'] != BG).sum())} objects), {len(va['seg_label'])} val; "
          f"data {t_data:.0f} s", file=sys.stderr)
    for ep in range(args.epochs):
        model.train()
        perm = torch.from_numpy(rng.permutation(n))
        tot = 0.0
        for i in range(0, n, args.batch):
            b = perm[i:i + args.batch]
            pts, box = augment(X[b], Bx[b], rng)
            pts = pts[:, torch.from_numpy(rng.permutation(pointcls.N_POINTS)[:TRAIN_POINTS])]
            pts = pts + 0.01 * torch.randn_like(pts)
            lo, bo = model(pts, Fe[b])
            loss = F.cross_entropy(lo, Y[b], weight=w, label_smoothing=0.05)
            hb = Hb[b]
            if hb.any():
                loss = loss + F.smooth_l1_loss(bo[hb], box[hb], beta=0.2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach()) * len(b)
        if ep % 5 == 4 or ep == args.epochs - 1:
            print(f"epoch {ep + 1}: loss {tot / n:.4f} val {evaluate(model, va)} ({time.time() - t1:.0f} s)",
                  file=sys.stderr)
    t_train = time.time() - t1
    val = evaluate(model, va)
    out = Path(args.out)
    data3d.export_onnx(model, (X[:2], Fe[:2]), out, ["points", "feats"], ["logits", "box"])
    write_card(out, args, val, n, t_data, t_train, tr, va)
    print(f"wrote {out} ({out.stat().st_size} bytes); val {val}")


def write_card(out: Path, args, val, n, t_data, t_train, tr, va):
    card = out.with_suffix(".md")
    text = f"""# pointcls.onnx — the segment classifier of the 3D branch

PointNet over one depth segment (fusemap/models/pointcls.py documents inputs and outputs):
shared per-point MLP 4-32-64-128 (LayerNorm, ReLU), max pool, plus an MLP 8-32 of segment
features, then 160-128-128 and two heads: `logits` (31 classes, background last) and `box`
(amodal cuboid relative to the segment's visible box). Inputs `points` (B, 256, 4), `feats`
(B, 8), float32; batch dynamic.

- file: `{out.as_posix()}`, {out.stat().st_size} bytes
- SHA-256: `{data3d.sha256(out)}`
- command: `.venv/bin/python -m training.train_pointcls --out {args.out} --kinect {args.kinect}` (`make train-3d`)
- seeds: torch {args.seed}, numpy {args.seed}; 1 CPU thread; {args.epochs} epochs, batch {args.batch},
  AdamW + one-cycle (max lr 3e-3), class weights 1/sqrt(frequency), label smoothing 0.05,
  smooth-L1 box loss on object segments; augmentation: 90-degree turns, mirror, 1 cm jitter,
  a random 128 of the 256 points per step
- data: {n} segments ({int((tr['seg_label'] != BG).sum())} matched to an object) from
  {int(tr['n_frames'])} depth frames of the train split (variations 1-3, layout seeds
  {data3d.SEGMENTS_TRAIN['seeds']}, {data3d.SEGMENTS_TRAIN['frames']} frames per scene, 320x240{_kinect_line(args)}); label = the
  ground-truth instance holding >= {data3d.PURITY:.0%} of the segment's pixels, else background
- time: data {t_data:.0f} s in this run (rendering + segmentation of the cache took
  {float(tr['seconds']) + float(va['seconds']):.0f} s when it was built), training {t_train:.0f} s
  on {_machine()}
- recipe: six layouts for 40 epochs, chosen on the validation split's maps over three layouts
  for 25 epochs and six for 25 (`bench_modes.py --split val`, see docs/benchmarks.md)
- validation (variation 4, seed 0, 12 frames per scene; these numbers chose nothing):
  segment accuracy {val['accuracy']:.3f}, object-segment accuracy {val['object_accuracy']:.3f},
  background recall {val['background_recall']:.3f}, box L1 {val['box_l1']:.3f}
  ({val['segments']} segments, {val['object_segments']} objects)
- test-split 3D mAP: see `fusemap models eval-3d` and the README of the models
"""
    card.write_text(text)


def _kinect_line(args) -> str:
    k = data3d.SEGMENTS_KINECT
    return (f"; and layout seeds {k['seeds']} through a Kinect's look with clutter, fusemap.sim.sensor and "
            f"fusemap.sim.clutter" if args.kinect else "")


def _machine():
    try:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
        from machine import describe

        return describe()
    except Exception:
        return "unknown machine"


if __name__ == "__main__":
    main()

"""Train the VoteNet-lite detector (fusemap.models.votenet) and export it to ONNX.

    .venv/bin/python -m training.train_votenet --out fusemap/models/weights/votenet.onnx

Data: the same cached train-split frames as the segment classifier (training/data3d.py): per
frame 384 farthest-point seeds with their two ball-query groups, each seed labelled with its
pixel's ground-truth instance (objectness), that object's class, the offset to its ground-truth
centre (the vote) and its full extent. Validation (variation 4) is only reported. Fixed seeds;
one CPU thread. Writes the ONNX file and its model card.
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

from fusemap.models import votenet
from training import data3d
from training.train_pointcls import _machine, mlp


class VoteNetLite(nn.Module):
    def __init__(self):
        super().__init__()
        self.g1 = mlp(3, 32, 64)
        self.g2 = mlp(3, 32, 64)
        self.s = mlp(3, 32)
        self.fuse = mlp(160, 128)
        self.head = mlp(256, 128, 128)
        self.out = nn.Linear(128, 3 + 1 + votenet.N_CLASSES + 3)

    def forward(self, group1, group2, seeds):
        a = self.g1(group1).max(dim=2).values
        b = self.g2(group2).max(dim=2).values
        h = self.fuse(torch.cat([a, b, self.s(seeds)], -1))
        g = h.max(dim=1, keepdim=True).values.expand_as(h)
        o = self.out(self.head(torch.cat([h, g], -1)))
        C = votenet.N_CLASSES
        return o[..., :3], o[..., 3], o[..., 4:4 + C], o[..., 4 + C:]


def rot90(t, k):
    """Turn the last-dim xy of t by k * 90 degrees about z (a copy)."""
    t = t.clone()
    for _ in range(k):
        x, y = t[..., 0].clone(), t[..., 1].clone()
        t[..., 0], t[..., 1] = -y, x
    return t


def augment(g1, g2, s, tgt, rng):
    k = int(rng.integers(4))
    g1, g2, s = rot90(g1, k), rot90(g2, k), rot90(s, k)
    tgt = tgt.clone()
    tgt[..., 2:5] = rot90(tgt[..., 2:5], k)
    if k % 2:
        tgt[..., [5, 6]] = tgt[..., [6, 5]]
    if rng.random() < 0.5:
        for t in (g1, g2, s):
            t[..., 0] = -t[..., 0]
        tgt[..., 2] = -tgt[..., 2]
    return g1, g2, s, tgt


def losses(out, tgt, valid):
    votes, obj, cls, size = out
    pos = (tgt[..., 0] > 0.5) & valid
    l_obj = F.binary_cross_entropy_with_logits(obj[valid], tgt[..., 0][valid])
    if pos.any():
        l_vote = F.smooth_l1_loss(votes[pos], tgt[..., 2:5][pos], beta=0.05)
        l_cls = F.cross_entropy(cls[pos], tgt[..., 1][pos].long(), label_smoothing=0.05)
        l_size = F.smooth_l1_loss(size[pos], torch.log(tgt[..., 5:8][pos].clamp(min=0.01)), beta=0.1)
    else:
        l_vote = l_cls = l_size = obj.sum() * 0
    return l_obj + 5 * l_vote + l_cls + l_size, (float(l_obj), float(l_vote), float(l_cls), float(l_size))


def tensors(d):
    return (torch.from_numpy(d["vote_group1"].astype(np.float32)), torch.from_numpy(d["vote_group2"].astype(np.float32)),
            torch.from_numpy(d["vote_seeds"]), torch.from_numpy(d["vote_target"]), torch.from_numpy(d["vote_seed_valid"]))


def evaluate(model, d):
    g1, g2, s, tgt, valid = tensors(d)
    model.eval()
    with torch.no_grad():
        out = model(g1, g2, s)
        _, parts = losses(out, tgt, valid)
    votes, obj, cls, size = out
    pos = (tgt[..., 0] > 0.5) & valid
    acc_obj = float(((obj > 0) == (tgt[..., 0] > 0.5))[valid].float().mean())
    acc_cls = float((cls.argmax(-1) == tgt[..., 1].long())[pos].float().mean())
    vote_err = float((votes - tgt[..., 2:5])[pos].norm(dim=-1).median())
    return {"objectness_accuracy": round(acc_obj, 4), "class_accuracy": round(acc_cls, 4),
            "median_vote_error_m": round(vote_err, 4), "losses": [round(x, 4) for x in parts]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="fusemap/models/weights/votenet.onnx")
    ap.add_argument("--epochs", type=int, default=18)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    tr = data3d.load(**data3d.TRAIN)
    va = data3d.load(**data3d.VAL)
    t_data = time.time() - t0
    G1, G2, S, T, V = tensors(tr)
    n = len(G1)
    model = VoteNetLite()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    steps = args.epochs * ((n + args.batch - 1) // args.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 3e-3, total_steps=steps, pct_start=0.15)
    print(f"{n} train frames, {len(va['vote_seeds'])} val; data {t_data:.0f} s", file=sys.stderr)
    t1 = time.time()
    for ep in range(args.epochs):
        model.train()
        perm = torch.from_numpy(rng.permutation(n))
        tot = 0.0
        for i in range(0, n, args.batch):
            b = perm[i:i + args.batch]
            g1, g2, s, tgt = augment(G1[b], G2[b], S[b], T[b], rng)
            loss, _ = losses(model(g1, g2, s), tgt, V[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach()) * len(b)
        if ep % 3 == 2 or ep == args.epochs - 1:
            print(f"epoch {ep + 1}: loss {tot / n:.4f} val {evaluate(model, va)} ({time.time() - t1:.0f} s)",
                  file=sys.stderr)
    t_train = time.time() - t1
    val = evaluate(model, va)
    out = Path(args.out)
    data3d.export_onnx(model, (G1[:1], G2[:1], S[:1]), out, ["group1", "group2", "seeds"],
                       ["votes", "objectness", "cls_logits", "log_size"])
    card = out.with_suffix(".md")
    card.write_text(f"""# votenet.onnx — the VoteNet-lite detector of the 3D branch

VoteNet family (Qi et al. 2019), sized for the CPU; fusemap/models/votenet.py documents the
numpy sampling and grouping, inputs, outputs and vote clustering. Per seed: PointNet MLPs over
two ball-query groups (16 points within {votenet.R1} m: 3-32-64; 32 points within {votenet.R2} m:
3-32-64) and the seed position (3-32), fused 160-128, a max-pooled frame context joined to each
seed, heads 256-128-128 -> votes (3), objectness (1), class logits (30), log size (3). Inputs
`group1` (B, {votenet.N_SEEDS}, {votenet.K1}, 3), `group2` (B, {votenet.N_SEEDS}, {votenet.K2}, 3),
`seeds` (B, {votenet.N_SEEDS}, 3), float32; {votenet.N_POINTS} points sampled per frame.

- file: `{out.as_posix()}`, {out.stat().st_size} bytes
- SHA-256: `{data3d.sha256(out)}`
- command: `.venv/bin/python -m training.train_votenet --out {args.out}` (`make train-3d`)
- seeds: torch {args.seed}, numpy {args.seed}; 1 CPU thread; {args.epochs} epochs, batch {args.batch}
  frames, AdamW + one-cycle (max lr 3e-3); loss = objectness BCE + 5 x vote smooth-L1 + class CE
  + log-size smooth-L1; augmentation: 90-degree turns about z, mirror
- data: {n} depth frames of the train split (variations 1-3, layout seeds {data3d.TRAIN['seeds']},
  {data3d.TRAIN['frames']} frames per scene, 320x240), floor / walls / ceiling removed by depth
  segmentation; a seed is positive when its pixel belongs to a ground-truth object
- time: data {t_data:.0f} s in this run (rendering + segmentation of the cache took
  {float(tr['seconds']) + float(va['seconds']):.0f} s when it was built), training {t_train:.0f} s on {_machine()}
- validation (variation 4, seed 0, 12 frames per scene; never used to choose anything): {val}
- test-split 3D mAP: see `fusemap models eval-3d`
""")
    print(f"wrote {out} ({out.stat().st_size} bytes); val {val}")


if __name__ == "__main__":
    main()

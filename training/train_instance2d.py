"""Train FuseMap's 2D instance-segmentation model on the synthetic world and export it to ONNX.

    .venv/bin/python -m training.train_instance2d --out fusemap/models/weights/instance2d.onnx

(``make train-2d``). Fixed seeds, torch on the CPU with 2 threads (the machine's 2 cores). Steps:

1. render (or load from ``data/instance2d/``) the train split (variations 1-3, the
   ``--train-seeds`` layouts, day and night), render-time domain-randomised train frames
   (``data2d.render_randomised``: lights, materials, sensor noise, camera height, pitch, roll and
   field of view; layout seeds 4-6) and the val split (variation 4, seed 0, day and night) at 320x240;
2. train ``training.net2d.FuseNet2D`` on random crops at a random zoom with flips, colour /
   brightness / gamma jitter and noise, and (``--strong-prob`` of the crops) image-level domain
   randomisation (``data2d.augment``): class-balanced cross-entropy (3x on pixels of small
   instances), binary cross-entropy of the stride-2 foreground refinement (``--hires``), focal
   loss on the centre heatmap, L1 on the offsets of instance pixels; a checkpoint every
   ``--ckpt-every`` steps;
3. save a checkpoint ``data/instance2d/<name>.pt`` (git-ignored);
4. export ONNX (opset 17) with the class list and the thresholds in its metadata;
5. choose the centre and foreground thresholds on the val split (mean of day and night AP50);
6. evaluate on the test split (reporting only, nothing is chosen on it; per class too) and write
   the model card ``<out>.md`` (SHA-256, command, times, numbers).

``--from-checkpoint`` skips training (steps 4-6 only).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from fusemap.types.classes import CLASS_LIST, LARGE_CLASSES, SMALL_CLASSES
from training import data2d

THRESHOLDS = (0.1, 0.2, 0.3, 0.4)
FG_THRESHOLDS = (0.0, 1.0, 2.0, 3.0)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("fusemap/models/weights/instance2d.onnx"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--crop", default="224x176", help="training crop WxH")
    p.add_argument("--lr", type=float, default=4e-3)
    p.add_argument("--train-frames", type=int, default=16, help="frames per scene, seed and time")
    p.add_argument("--train-seeds", default="0,1,2,3,8,9")
    p.add_argument("--val-frames", type=int, default=8)
    p.add_argument("--test-frames", type=int, default=10)
    p.add_argument("--max-minutes", type=float, default=80.0,
                   help="training time budget: the schedule ends at --steps or at this, whichever first")
    p.add_argument("--foreground-threshold", type=float, default=-1.0,
                   help="fix the foreground log-odds threshold; negative (default): choose it by val "
                        "mask AP50 together with the centre threshold")
    p.add_argument("--strong-aug", type=int, default=1, help="image-level domain randomisation (1) or not (0)")
    p.add_argument("--scale-range", default="0.8,1.25", help="random zoom of the training crops, min,max")
    p.add_argument("--adaptive-sigma", type=int, default=1, help="heatmap sigma from the instance size (1) or 8 px (0)")
    p.add_argument("--bg-weight", type=float, default=0.5, help="lower clip of the class weights (background's weight)")
    p.add_argument("--dr-seeds", default="4,5,6", help="layout seeds of the render-time randomised train frames ('' = none)")
    p.add_argument("--dr-fraction", type=float, default=0.25,
                   help="share of each batch drawn from the randomised frames (negative: in proportion to their number)")
    p.add_argument("--strong-prob", type=float, default=0.5, help="share of the training crops given the image-level randomisation")
    p.add_argument("--dr-frames", type=int, default=16, help="randomised frames per scene, seed and time")
    p.add_argument("--dr-sensor", default="render", choices=("render", "kinect"),
                   help="the randomised frames' look: the renderer's own or a Kinect's (fusemap.sim.sensor)")
    p.add_argument("--dr-clutter", type=int, default=0, help="background clutter and worn materials in the randomised frames (1) or not (0)")
    p.add_argument("--hires", type=int, default=1, help="stride-2 refinement of the semantic logits and offsets (1) or not (0)")
    p.add_argument("--ckpt-every", type=int, default=250, help="save the checkpoint every this many steps")
    p.add_argument("--center-thresholds", default=",".join(map(str, THRESHOLDS)))
    p.add_argument("--fg-thresholds", default=",".join(map(str, FG_THRESHOLDS)))
    p.add_argument("--ckpt-name", default=None, help="checkpoint file name under data/instance2d (default <out stem>.pt)")
    p.add_argument("--from-checkpoint", action="store_true")
    p.add_argument("--no-test", action="store_true", help="skip the test-split evaluation")
    return p.parse_args(argv)


def class_weights(semantic: np.ndarray, lo: float = 0.2) -> np.ndarray:
    """Inverse square-root frequency weights, normalised to mean 1 over pixels, clipped to
    [0.2, 10] (background gets 0.2). This biases the net towards object classes around small
    objects; the foreground threshold chosen on val compensates at inference."""
    freq = np.bincount(semantic.ravel(), minlength=len(CLASS_LIST)).astype(np.float64)
    freq = freq / freq.sum()
    w = np.where(freq > 0, 1.0 / np.sqrt(np.maximum(freq, 1e-8)), 0.0)
    w = w / (w * freq).sum()
    return np.clip(w, lo, 10.0).astype(np.float32)


def batch(rng, data, idx, crop, strong=0.0, scale_range=(1.0, 1.0), adaptive_sigma=False):
    xs, sems, heats, offs, offws, smalls = [], [], [], [], [], []
    for i in idx:
        x, inst, sem = data2d.augment(rng, data["rgb"][i], data["depth"][i], data["instance"][i],
                                      data["semantic"][i], crop, strong=bool(rng.random() < strong),
                                      scale_range=scale_range)
        s, h, o, ow, sm = data2d.make_targets(inst, sem, adaptive_sigma=adaptive_sigma)
        xs.append(x); sems.append(s); heats.append(h); offs.append(o); offws.append(ow); smalls.append(sm)
    return [np.stack(a) for a in (xs, sems, heats, offs, offws, smalls)]


def losses(torch, F, net_out, tgt, cw):
    from training.net2d import OFFSET_SCALE
    x, s, h, o, ow, sm = tgt
    size = s.shape[-2:]
    w = cw[s] * (1.0 + 2.0 * sm)

    def ce(logits):
        logits = F.interpolate(logits, size=size, mode="bilinear", align_corners=False)
        return (F.cross_entropy(logits, s, reduction="none") * w).sum() / w.sum()

    if len(net_out) == 4:       # hires: + binary cross-entropy of the stride-2 foreground log-odds
        sem4, fg2, heat, off = net_out
        fg2 = F.interpolate(fg2, size=size, mode="bilinear", align_corners=False)[:, 0]
        obj = (s != cw.shape[0] - 1).float()
        wf = 1.0 + 2.0 * sm
        l_sem = ce(sem4) + (F.binary_cross_entropy_with_logits(fg2, obj, reduction="none") * wf).sum() / wf.sum()
    else:
        sem, heat, off = net_out
        l_sem = ce(sem)
    p = torch.sigmoid(heat[:, 0]).clamp(1e-4, 1 - 1e-4)
    pos = h >= 0.999
    l_pos = -(torch.log(p) * (1 - p) ** 2)[pos].sum()
    l_neg = -(torch.log(1 - p) * p ** 2 * (1 - h) ** 4)[~pos].sum()
    l_heat = (l_pos + l_neg) / pos.sum().clamp(min=1)
    off = F.interpolate(off, size=size, mode="bilinear", align_corners=False)
    l_off = ((off - o / OFFSET_SCALE).abs().sum(1) * ow).sum() / ow.sum().clamp(min=1)
    return l_sem, l_heat, l_off


def train(args, log):
    import torch
    import torch.nn.functional as F
    from training.net2d import FuseNet2D

    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    seeds = tuple(int(s) for s in args.train_seeds.split(","))
    t0 = time.time()
    data = data2d.render_split("train", args.train_frames, seeds=seeds)
    log(f"train split: {len(data['rgb'])} frames ({int(data['night'].sum())} night), loaded in {time.time() - t0:.0f} s")
    n_plain = len(data["rgb"])
    if args.dr_seeds:
        t1 = time.time()
        dr = data2d.render_randomised(args.dr_frames, seeds=tuple(int(s) for s in args.dr_seeds.split(",")),
                                      sensor=args.dr_sensor, clutter=bool(args.dr_clutter))
        log(f"randomised train frames: {len(dr['rgb'])} ({int(dr['night'].sum())} night), in {time.time() - t1:.0f} s")
        data = {k: np.concatenate([data[k], dr[k]]) for k in data}
    n = len(data["rgb"])
    cw = torch.from_numpy(class_weights(data["semantic"][::4], args.bg_weight))   # every 4th frame: fast, near the same
    scale_range = tuple(float(v) for v in args.scale_range.split(","))
    cw_, ch_ = (int(v) for v in args.crop.split("x"))
    crop = (ch_, cw_)
    net = FuseNet2D(len(CLASS_LIST), hires=bool(args.hires))
    log(f"FuseNet2D: {sum(p.numel() for p in net.parameters())} parameters")
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    net.train()
    t_train = time.time()
    avg = None
    done = 0
    budget = args.max_minutes * 60.0
    for step in range(args.steps):
        # warm-up, then cosine decay over the progress, which is the larger of the steps done and
        # the training time spent: on a loaded machine the time budget ends the schedule properly
        progress = max(step / args.steps, (time.time() - t_train) / budget)
        if progress >= 1.0:
            log(f"stopping at step {step}: the --max-minutes {args.max_minutes} budget is spent")
            break
        warm = min(1.0, (step + 1) / (0.05 * args.steps))
        lr = args.lr / 200 + (args.lr - args.lr / 200) * 0.5 * (1 + np.cos(np.pi * progress))
        for g in opt.param_groups:
            g["lr"] = lr * (0.05 + 0.95 * warm)
        if args.dr_fraction >= 0 and n > n_plain:
            from_dr = rng.random(args.batch) < args.dr_fraction
            idx = np.where(from_dr, rng.integers(n_plain, n, size=args.batch), rng.integers(0, n_plain, size=args.batch))
        else:
            idx = rng.integers(0, n, size=args.batch)
        tgt = [torch.from_numpy(a) for a in batch(rng, data, idx, crop, args.strong_prob * bool(args.strong_aug), scale_range,
                                                  bool(args.adaptive_sigma))]
        out = net(tgt[0])
        l_sem, l_heat, l_off = losses(torch, F, out, tgt, cw)
        loss = l_sem + l_heat + l_off
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        done = step + 1
        cur = np.array([loss.item(), l_sem.item(), l_heat.item(), l_off.item()])
        avg = cur if avg is None else 0.95 * avg + 0.05 * cur
        if done % 50 == 0 or done == 1:
            el = time.time() - t_train
            log(f"step {done}/{args.steps}  loss {avg[0]:.3f} (sem {avg[1]:.3f} heat {avg[2]:.3f} off {avg[3]:.3f})"
                f"  lr {lr:.2e}  {el / done:.2f} s/step  {el / 60:.1f} min")
        if args.ckpt_every and done % args.ckpt_every == 0:
            save_checkpoint(torch, net, done, time.time() - t_train, args)
    secs = time.time() - t_train
    ckpt = save_checkpoint(torch, net, done, secs, args)
    log(f"trained {done} steps in {secs / 60:.1f} min; checkpoint {ckpt}")
    return ckpt


def save_checkpoint(torch, net, done, secs, args) -> Path:
    ckpt = checkpoint_path(args.out, args.ckpt_name)
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    tmp = ckpt.with_suffix(".tmp")
    torch.save({"state_dict": net.state_dict(), "steps": done, "train_seconds": secs,
                "args": vars(args) | {"out": str(args.out)}}, tmp)
    tmp.replace(ckpt)
    return ckpt


def export(ckpt: Path, out: Path, center_threshold: float, min_pixels: int, log, foreground_threshold: float = 0.0):
    import onnx
    import torch
    from training.net2d import Exported, FuseNet2D

    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    net = FuseNet2D(len(CLASS_LIST), hires=bool(state["args"].get("hires", 0)))
    net.load_state_dict(state["state_dict"])
    net.eval()
    model = Exported(net, CLASS_LIST.index("background")).eval()
    x = torch.zeros(1, 4, 240, 320)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(model, (x,), str(out), input_names=["image"],
                      output_names=["semantic_prob", "foreground", "center", "offset"], opset_version=17, dynamo=False,
                      dynamic_axes={"image": {2: "height", 3: "width"}, "semantic_prob": {2: "h4", 3: "w4"},
                                    "foreground": {2: "height", 3: "width"},
                                    "center": {2: "h4", 3: "w4"}, "offset": {2: "height", 3: "width"}})
    m = onnx.load(str(out))
    meta = {"name": "fusemap-instance2d", "class_list": "|".join(CLASS_LIST),
            "center_threshold": str(center_threshold), "min_pixels": str(min_pixels),
            "foreground_threshold": str(foreground_threshold),
            "input": "image (1,4,H,W) float32: R,G,B / 255 and depth metres / 4 (0 = no return); H, W multiples of 16",
            "steps": str(state["steps"])}
    del m.metadata_props[:]
    for k, v in meta.items():
        m.metadata_props.add(key=k, value=v)
    onnx.save(m, str(out))
    log(f"exported {out} ({out.stat().st_size / 1e6:.2f} MB), centre threshold {center_threshold}")
    return state


def checkpoint_path(out: Path, name: str | None = None) -> Path:
    """The torch checkpoint of a run, under the git-ignored data folder."""
    return data2d.DATA_DIR / (name or (out.stem + ".pt"))


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def main(argv=None):
    args = parse_args(argv)
    import torch
    torch.set_num_threads(args.threads)
    t_all = time.time()

    def log(msg):
        print(f"[{time.time() - t_all:6.0f} s] {msg}", file=sys.stderr, flush=True)

    from fusemap.eval.detection2d import evaluate_frames, render_eval_frames
    ckpt = checkpoint_path(args.out, args.ckpt_name)
    if not args.from_checkpoint:
        ckpt = train(args, log)
    # threshold choice on val
    val = render_eval_frames("val", args.val_frames)
    state = export(ckpt, args.out, THRESHOLDS[1], data2d.MIN_INSTANCE_PIXELS, log)
    val_results = {}
    for fgt in (float(v) for v in args.fg_thresholds.split(",")):
        for thr in (float(v) for v in args.center_thresholds.split(",")):
            r = evaluate_frames(args.out, val, center_threshold=thr, threads=args.threads, foreground_threshold=fgt)
            val_results[(thr, fgt)] = r
            log(f"val centre {thr} foreground {fgt}: AP50 day {r['day']['AP50']:.3f} night {r['night']['AP50']:.3f}  "
                f"AP50:95 day {r['day']['AP50:95']:.3f} night {r['night']['AP50:95']:.3f}")
    cands = [t for t in val_results if args.foreground_threshold < 0 or t[1] == args.foreground_threshold]
    if not cands:
        raise SystemExit(f"--foreground-threshold must be one of --fg-thresholds or negative")
    best = max(cands, key=lambda t: (val_results[t]["day"]["AP50"] + val_results[t]["night"]["AP50"]) / 2)
    export(ckpt, args.out, best[0], data2d.MIN_INSTANCE_PIXELS, log, foreground_threshold=best[1])
    test = None
    if not args.no_test:
        frames = render_eval_frames("test", args.test_frames)
        test = evaluate_frames(args.out, frames, threads=1)
        log(f"test: AP50 day {test['day']['AP50']:.3f} night {test['night']['AP50']:.3f}; "
            f"{test['ms_per_frame']:.1f} ms/frame")
        test["per_class"] = per_class_ap50(args.out, frames)
    card = args.out.with_suffix(".md")
    write_card(card, args, state, best, val_results, test)
    log(f"model card {card}; total {(time.time() - t_all) / 60:.1f} min")
    summary = {"onnx": str(args.out), "sha256": sha256(args.out), "center_threshold": best[0],
               "foreground_threshold": best[1], "val": val_results[best], "test": test}
    print(json.dumps(summary, indent=1, default=float))


def per_class_ap50(onnx: Path, frames: list[dict]) -> dict:
    """Per-class mask AP50 and ground-truth counts by time of day (thresholds from the metadata)."""
    from fusemap.eval.mask_ap import MaskAP, gt_from_frame
    from fusemap.models.instance2d import Instance2DModel

    model = Instance2DModel(onnx, threads=1)
    bg = CLASS_LIST.index("background")
    acc = {t: MaskAP(len(CLASS_LIST)) for t in ("day", "night")}
    for fr in frames:
        det = model.predict(fr["rgb"], fr["depth"])
        gm, gl = gt_from_frame(fr["instance"], fr["semantic"], bg, data2d.MIN_INSTANCE_PIXELS)
        acc[fr["time"]].add(gm, gl, det.masks, det.labels, det.scores)
    out = {}
    for t, a in acc.items():
        pc = a.per_class()
        out[t] = {c: {"AP50": None if not np.isfinite(pc[i, 0]) else float(pc[i, 0]), "gt": int(a.n_gt[i])}
                  for i, c in enumerate(CLASS_LIST) if c != "background"}
    return out


def per_class_table(pc: dict) -> str:
    def f(v):
        return "n/a" if v["AP50"] is None else f"{v['AP50']:.3f}"
    lines = ["| class | group | GT day | AP50 day | GT night | AP50 night |", "|---|---|---|---|---|---|"]
    for group, names in (("small", SMALL_CLASSES), ("large", LARGE_CLASSES)):
        for c in CLASS_LIST:
            if c in names:
                d, n = pc["day"][c], pc["night"][c]
                lines.append(f"| {c} | {group} | {d['gt']} | {f(d)} | {n['gt']} | {f(n)} |")
    return "\n".join(lines)


def _fmt(r, key):
    v = r.get(key) if r else None
    return "n/a" if v is None else f"{v:.3f}"


def status_line(test) -> str:
    if not test:
        return "Not evaluated on test."
    day, ms = test["day"]["AP50"], test["ms_per_frame"]
    ok_ap, ok_ms = day is not None and day >= 0.70, ms is not None and ms <= 30
    return (f"AP50 by day {day:.3f}: goal {'met' if ok_ap else 'NOT met'}; "
            f"{ms:.1f} ms per frame: goal {'met' if ok_ms else 'NOT met'}.")


def write_card(card: Path, args, state, best, val_results, test):
    from fusemap.eval.detection2d import format_results
    import torch
    from training.net2d import FuseNet2D
    n_params = sum(p.numel() for p in FuseNet2D(len(CLASS_LIST), hires=bool(state["args"].get("hires", 0))).parameters())
    tmpl_path = Path(__file__).with_name("instance2d_card.md")
    tmpl = tmpl_path.read_text()
    val = val_results[best]
    fill = {
        "SHA256": sha256(args.out),
        "SIZE_MB": f"{args.out.stat().st_size / 1e6:.2f}",
        "PARAMS": f"{n_params:,}",
        "STEPS": str(state["steps"]),
        "TRAIN_MIN": f"{state['train_seconds'] / 60:.1f}",
        "SEC_PER_STEP": f"{state['train_seconds'] / max(state['steps'], 1):.2f}",
        "BATCH": str(state["args"]["batch"]),
        "CROP": state["args"]["crop"],
        "LR": str(state["args"]["lr"]),
        "SEEDS": state["args"]["train_seeds"],
        "TRAIN_FRAMES": str(state["args"]["train_frames"]),
        "THRESHOLD": str(best[0]),
        "FG_THRESHOLD": str(best[1]),
        "VAL_TABLE": "\n".join(f"| {t[0]} | {t[1]} | {val_results[t]['day']['AP50']:.3f} | {val_results[t]['night']['AP50']:.3f} | "
                               f"{val_results[t]['day']['AP50:95']:.3f} | {val_results[t]['night']['AP50:95']:.3f} |"
                               for t in val_results),
        "TEST": format_results(test) if test else "(not evaluated: --no-test)",
        "TEST_JSON": json.dumps(test, indent=1, default=float) if test else "{}",
        "PER_CLASS": per_class_table(test["per_class"]) if test else "(not evaluated: --no-test)",
        "DR_SEEDS": state["args"].get("dr_seeds", "") or "none",
        "DR_FRAMES": str(state["args"].get("dr_frames", 0)),
        "STRONG": "on" if state["args"].get("strong_aug", 0) else "off",
        "SCALES": str(state["args"].get("scale_range", "1,1")),
        "BG_WEIGHT": str(state["args"].get("bg_weight", 0.2)),
        "SIGMA": "a quarter of sqrt(instance area), 2-8 px" if state["args"].get("adaptive_sigma", 0) else "8 px",
        "HIRES": "on" if state["args"].get("hires", 0) else "off",
        "THREADS": str(state["args"].get("threads", 1)),
        "MAX_MIN": str(state["args"].get("max_minutes", "")),
        "TORCH": torch.__version__,
        "STATUS": status_line(test),
    }
    for k, v in fill.items():
        tmpl = tmpl.replace("{{" + k + "}}", v)
    card.write_text(tmpl)


if __name__ == "__main__":
    main()

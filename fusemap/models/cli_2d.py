"""``fusemap models eval-2d``: COCO-style mask AP of the 2D instance-segmentation model on a split."""

from __future__ import annotations

import json
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval-2d", help="mask AP of the 2D model on a split of the synthetic world",
        description="COCO-style mask AP50 and AP50:95 (per class, 101-point interpolation, mean over classes "
                    "with ground truth) of the 2D instance-segmentation model on frames of the synthetic world "
                    "at 320x240, by day and by night, over all / small / large classes, and ms per frame. "
                    "Ground truth: instance-image regions of at least 20 pixels.")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--frames-per-scene", type=int, default=10, metavar="N",
                   help="frames per scene and time of day (default 10)")
    p.add_argument("--model", default=None, metavar="PATH", help="ONNX file (default: the committed model)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")
    p.add_argument("--center-threshold", type=float, default=None, metavar="T",
                   help="override the model's centre threshold")
    p.add_argument("--json", action="store_true", help="print the scores as one JSON document")
    p.set_defaults(func=run)


def run(args) -> int:
    from fusemap.models.eval2d import evaluate_frames, format_results, render_eval_frames
    from fusemap.models.instance2d import DEFAULT_MODEL, Instance2DModel
    from fusemap.models.onnx_runtime import ModelError

    if args.frames_per_scene < 1:
        print("fusemap models eval-2d: --frames-per-scene must be at least 1", file=sys.stderr)
        return 2
    if args.threads < 1:
        print("fusemap models eval-2d: --threads must be at least 1", file=sys.stderr)
        return 2
    try:
        model = Instance2DModel(args.model or DEFAULT_MODEL, threads=args.threads,
                                center_threshold=args.center_threshold)
    except ModelError as e:
        print(f"fusemap models eval-2d: {e}", file=sys.stderr)
        return 2
    print(f"rendering {args.split} frames ...", file=sys.stderr, flush=True)
    frames = render_eval_frames(args.split, args.frames_per_scene)
    res = evaluate_frames(model, frames)
    res |= {"split": args.split, "model": str(model.path), "frames_per_scene": args.frames_per_scene}
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        print(f"split {args.split}, model {model.path}")
        print(format_results(res))
    return 0

"""``fusemap models eval-3d``: per-frame 3D mAP of the 3D branch's methods on a split."""

from __future__ import annotations

import json
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval-3d", help="3D mAP of the 3D branch (segments, votenet) on a split of the synthetic world",
        description="Per-frame 3D mAP at IoU 0.25 and 0.5 (all, small and large classes) and ms per frame of "
                    "the 3D branch on frames of the synthetic world. Per-frame ground truth: objects with at "
                    "least --min-visible depth pixels (at 320x240, scaled with the image), full cuboids.")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--method", default="all", choices=("segments", "votenet", "all"))
    p.add_argument("--frames-per-scene", type=int, default=10, metavar="N")
    p.add_argument("--size", default="320x240", metavar="WxH")
    p.add_argument("--min-visible", type=int, default=100, metavar="PIXELS")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", action="store_true", help="print the scores as one JSON document")
    p.set_defaults(func=run)


def run(args) -> int:
    from fusemap.models.eval3d import evaluate, format_table
    from fusemap.models.onnx_runtime import ModelError

    try:
        w, h = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        print(f"fusemap models eval-3d: --size must be WxH, got {args.size!r}", file=sys.stderr)
        return 2
    if args.frames_per_scene < 1:
        print("fusemap models eval-3d: --frames-per-scene must be at least 1", file=sys.stderr)
        return 2
    methods = ("segments", "votenet") if args.method == "all" else (args.method,)
    try:
        res = evaluate(methods, args.split, args.frames_per_scene, (w, h), args.threads, args.min_visible,
                       progress=lambda n: print(f"\r  {n} frames", end="", file=sys.stderr, flush=True))
    except ModelError as e:
        print(f"\nfusemap models eval-3d: {e}", file=sys.stderr)
        return 2
    print(file=sys.stderr)
    print(json.dumps(res) if args.json else format_table(res))
    return 0

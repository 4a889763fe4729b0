"""``fusemap models``: evaluate the detection branches (``eval-2d``, ``eval-3d``), export users'
Mask R-CNN weights (``export-maskrcnn``) and say what an ONNX file is and whether it fits
(``identify``: exit 0 it fits, 2 it does not, with the reason).

``export-maskrcnn`` exit codes: 0 exported; 2 bad input (a missing weights file, a file that is
not a state dict, a state dict of another architecture, bad options), reported as one line on
stderr. It needs torch and torchvision (``make install-train``).
"""

from __future__ import annotations

import argparse
import json
import sys

from fusemap.sim.world import World
from fusemap.types.units import parse_size

EXIT_OK = 0
EXIT_BAD_INPUT = 2


def register(subparsers) -> None:
    p = subparsers.add_parser("models", help="evaluate the detection models, export Mask R-CNN",
                              description="The detection branches' models.")
    sub = p.add_subparsers(dest="models_command", required=True, metavar="SUBCOMMAND")
    _register_eval_2d(sub)
    _register_eval_3d(sub)
    _register_export_maskrcnn(sub)
    _register_identify(sub)


def _register_identify(subparsers) -> None:
    p = subparsers.add_parser(
        "identify", help="what an ONNX file is to FuseMap and whether it fits",
        description="Tries the file as each kind of model FuseMap runs (our 2D net, a Mask R-CNN export, "
                    "the 3D segment classifier, VoteNet), runs the kind it is on one synthetic frame and "
                    "prints its classes against ours and the settings that run it. Exit 0: it fits; 2: it "
                    "does not (the reason is printed).")
    p.add_argument("path", help="the ONNX file")
    p.add_argument("--json", action="store_true", help="print the answer as one JSON document")
    p.set_defaults(func=run_identify)


def run_identify(args) -> int:
    from fusemap.models.identify import describe, identify  # lazy: onnxruntime, only the model commands run one

    frame = next(iter(World.build("miniroom:1", 0, "day").frames(1, 320, 240)))
    ident = identify(args.path, frame)
    print(json.dumps(ident.as_dict(), indent=1) if args.json else describe(ident))
    return EXIT_OK if ident.fits else EXIT_BAD_INPUT


def _register_eval_2d(subparsers) -> None:
    p = subparsers.add_parser(
        "eval-2d", help="mask AP of the 2D model on a split of the synthetic world",
        description="COCO-style mask AP50 and AP50:95 (per class, 101-point interpolation, mean over classes "
                    "with ground truth) of the 2D instance-segmentation model on frames of the synthetic world "
                    "at 320x240, by day and by night, over all / small / large classes, and ms per frame. "
                    "Ground truth: instance-image regions of at least 20 pixels.")
    p.add_argument("--split", default="test", choices=("train", "val", "test"),
                   help="the synthetic world's split to render frames of (default test)")
    p.add_argument("--frames-per-scene", type=int, default=10, metavar="N",
                   help="frames per scene and time of day (default 10)")
    p.add_argument("--model", default=None, metavar="PATH", help="ONNX file (default: the committed model)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")
    p.add_argument("--center-threshold", type=float, default=None, metavar="T",
                   help="override the model's centre threshold")
    p.add_argument("--size", default="320x240", metavar="WxH", help="frame size rendered (default 320x240)")
    p.add_argument("--max-width", type=int, default=None, metavar="PIXELS",
                   help="run the model on frames shrunk to at most this wide, as FUSEMAP_DETECTOR2D_MAX_WIDTH does "
                        "(0: at the frame's size; default: the model's own, 320)")
    p.add_argument("--json", action="store_true", help="print the scores as one JSON document")
    p.set_defaults(func=run_eval_2d)


def run_eval_2d(args) -> int:
    from fusemap.eval.detection2d import evaluate_frames, format_results, render_eval_frames  # lazy: onnxruntime
    from fusemap.models.instance2d import DEFAULT_MODEL, Instance2DModel  # lazy: onnxruntime, eval-2d only
    from fusemap.models.onnx_runtime import ModelError  # lazy: onnxruntime, only the model commands run one
    from fusemap.models.scaled import ScaledInput  # lazy: numpy, eval-2d only
    from fusemap.models.registry import DEFAULT_MAX_WIDTH  # lazy: onnxruntime, eval-2d only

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
    try:
        size = parse_size(args.size)
        width = DEFAULT_MAX_WIDTH["instance2d"] if args.max_width is None else args.max_width
        scaled = ScaledInput(model, width) if width else model
    except ValueError as e:
        print(f"fusemap models eval-2d: {e}", file=sys.stderr)
        return 2
    print(f"rendering {args.split} frames ...", file=sys.stderr, flush=True)
    frames = render_eval_frames(args.split, args.frames_per_scene, size)
    res = evaluate_frames(scaled, frames)
    res |= {"split": args.split, "model": str(model.path), "frames_per_scene": args.frames_per_scene,
            "size": f"{size[0]}x{size[1]}", "max_width": width}
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        print(f"split {args.split}, model {model.path}")
        print(format_results(res))
    return 0


def _register_eval_3d(subparsers) -> None:
    p = subparsers.add_parser(
        "eval-3d", help="3D mAP of the 3D branch (segments, votenet) on a split of the synthetic world",
        description="Per-frame 3D mAP at IoU 0.25 and 0.5 (all, small and large classes) and ms per frame of "
                    "the 3D branch on frames of the synthetic world. Per-frame ground truth: objects with at "
                    "least --min-visible depth pixels (at 320x240, scaled with the image), full cuboids.")
    p.add_argument("--split", default="test", choices=("train", "val", "test"),
                   help="the synthetic world's split to render frames of (default test)")
    p.add_argument("--method", default="all", choices=("segments", "votenet", "all"),
                   help="the 3D method: depth segments with the point classifier, VoteNet, or both (default all)")
    p.add_argument("--frames-per-scene", type=int, default=10, metavar="N",
                   help="frames per scene and time of day (default 10)")
    p.add_argument("--size", default="320x240", metavar="WxH", help="frame size rendered (default 320x240)")
    p.add_argument("--min-visible", type=int, default=100, metavar="PIXELS",
                   help="depth pixels an object needs at 320x240 to be in a frame's ground truth (default 100)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")
    p.add_argument("--json", action="store_true", help="print the scores as one JSON document")
    p.set_defaults(func=run_eval_3d)


def run_eval_3d(args) -> int:
    from fusemap.eval import detection3d  # lazy: onnxruntime, only the model commands run one
    from fusemap.models.onnx_runtime import ModelError  # lazy: onnxruntime, only the model commands run one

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
        res = detection3d.evaluate(methods, args.split, args.frames_per_scene, (w, h), args.threads, args.min_visible,
                       progress=lambda n: print(f"\r  {n} frames", end="", file=sys.stderr, flush=True))
    except ModelError as e:
        print(f"\nfusemap models eval-3d: {e}", file=sys.stderr)
        return 2
    print(file=sys.stderr)
    print(json.dumps(res) if args.json else detection3d.format_table(res))
    return 0


def _register_export_maskrcnn(subparsers) -> argparse.ArgumentParser:
    """Add ``export-maskrcnn`` to the ``fusemap models`` subparsers."""
    p = subparsers.add_parser(
        "export-maskrcnn", help="export torchvision Mask R-CNN weights to ONNX for the 2D branch",
        description="Export a torchvision maskrcnn_resnet50_fpn (or _v2) state dict to the ONNX file "
                    "FuseMap's 2D branch runs. Needs torch and torchvision; nothing is downloaded.",
        epilog="Exit status 2 means bad input (reported as one line). See docs/maskrcnn.md.")
    p.add_argument("--weights", required=True, metavar="FILE",
                   help="state dict (.pth) as saved by torch.save(model.state_dict()), or a checkpoint "
                        "dict with it under 'model'")
    p.add_argument("--out", required=True, metavar="MODEL.onnx", help="ONNX file to write")
    p.add_argument("--v2", action="store_true", help="the weights are maskrcnn_resnet50_fpn_v2's")
    p.add_argument("--size", default="640x480", metavar="WxH",
                   help="frame size traced (default 640x480); the file accepts any size")
    p.add_argument("--num-classes", type=int, default=91, help="classes of the box head, background "
                   "included (default 91, COCO)")
    p.add_argument("--categories", metavar="FILE", help="category names, one a line, background first "
                   "(required when --num-classes is not 91)")
    p.add_argument("--min-size", type=int, default=800, help="torchvision's resize: shorter side "
                   "(default 800, what COCO weights were trained at; smaller is faster)")
    p.add_argument("--max-size", type=int, default=1333, help="torchvision's resize: longest side cap "
                   "(default 1333)")
    p.add_argument("--box-score-thresh", type=float, default=0.05,
                   help="score below which the graph drops detections (default 0.05, torchvision's)")
    p.add_argument("--detections", type=int, default=100, help="most detections per image (default 100)")
    p.set_defaults(func=run_export_maskrcnn)
    return p


def _export_fail(message: str) -> int:
    print("fusemap models export-maskrcnn: error: " + " ".join(str(message).split()), file=sys.stderr)
    return EXIT_BAD_INPUT


def run_export_maskrcnn(args) -> int:
    try:
        size = parse_size(args.size)
    except ValueError as e:
        return _export_fail(f"--size: {e}")
    try:
        import torch  # noqa: F401  # lazy: torch, training only (make install-train)
        import torchvision  # noqa: F401  # lazy: torchvision, training only (make install-train)
    except ImportError as e:
        return _export_fail(f"torch and torchvision are needed for the export ({e}); run `make install-train`")
    from training.export_maskrcnn import ExportError, export, read_categories  # lazy: torch, training only

    try:
        categories = read_categories(args.categories, args.num_classes) if args.categories else None
        info = export(args.weights, args.out, v2=args.v2, size=size, num_classes=args.num_classes,
                      categories=categories, min_size=args.min_size, max_size=args.max_size,
                      box_score_thresh=args.box_score_thresh, detections=args.detections)
    except ExportError as e:
        return _export_fail(str(e))
    except OSError as e:  # the output folder cannot be written, the disk is full, ...
        return _export_fail(f"{e.filename or args.out}: {e.strerror or e}")
    print(f"exported {info['architecture']} in {info['seconds']:.1f} s ({info['bytes'] / 1e6:.0f} MB)",
          file=sys.stderr)
    print(info["path"])
    return EXIT_OK

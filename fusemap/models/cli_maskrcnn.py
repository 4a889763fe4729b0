"""``fusemap models export-maskrcnn``: a torchvision Mask R-CNN state dict to ONNX.

    fusemap models export-maskrcnn --weights FILE --out model.onnx [--v2] [--size 640x480]
        [--num-classes 91] [--categories FILE] [--min-size 800] [--max-size 1333]
        [--box-score-thresh 0.05] [--detections 100]

Prints the ONNX file's path. Exit codes: 0 exported; 2 bad input (a missing weights file, a
file that is not a state dict, a state dict of another architecture, bad options), reported as
one line on stderr. Needs torch and torchvision (``make install-train``).
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["register", "run"]

EXIT_OK = 0
EXIT_BAD_INPUT = 2


def register(subparsers) -> argparse.ArgumentParser:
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
    p.set_defaults(func=run)
    return p


def _fail(message: str) -> int:
    print("fusemap models export-maskrcnn: error: " + " ".join(str(message).split()), file=sys.stderr)
    return EXIT_BAD_INPUT


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size must be WIDTHxHEIGHT (e.g. 640x480), got {text!r}") from None
    return w, h


def run(args) -> int:
    try:
        size = parse_size(args.size)
    except ValueError as e:
        return _fail(str(e))
    try:
        import torch  # noqa: F401
        import torchvision  # noqa: F401
    except ImportError as e:
        return _fail(f"torch and torchvision are needed for the export ({e}); run `make install-train`")
    from fusemap.models.export_maskrcnn import ExportError, export, read_categories

    try:
        categories = read_categories(args.categories, args.num_classes) if args.categories else None
        info = export(args.weights, args.out, v2=args.v2, size=size, num_classes=args.num_classes,
                      categories=categories, min_size=args.min_size, max_size=args.max_size,
                      box_score_thresh=args.box_score_thresh, detections=args.detections)
    except ExportError as e:
        return _fail(str(e))
    except OSError as e:  # the output folder cannot be written, the disk is full, ...
        return _fail(f"{e.filename or args.out}: {e.strerror or e}")
    print(f"exported {info['architecture']} in {info['seconds']:.1f} s ({info['bytes'] / 1e6:.0f} MB)",
          file=sys.stderr)
    print(info["path"])
    return EXIT_OK

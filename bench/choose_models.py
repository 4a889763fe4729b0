"""The benchmarks' choice of models: the committed ones, or files given on the command line
(``--model-2d``, ``--model-2d-kind``, ``--model-3d``), loaded as the detector workers load them."""

from __future__ import annotations

import argparse

from fusemap.models.registry import MODELS_2D, load_2d, load_3d


def add_model_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--model-2d", default=None, metavar="PATH", help="ONNX file of the 2D model (default: the committed instance2d)")
    ap.add_argument("--model-2d-kind", default="instance2d", choices=sorted(MODELS_2D),
                    help="what --model-2d is (fusemap models identify says)")
    ap.add_argument("--model-3d", default=None, metavar="PATH", help="ONNX file of the segment classifier (default: the committed one)")


def chosen_models(args) -> dict:
    """Pipeline keyword arguments for the models the arguments name (none: the committed ones)."""
    out = {}
    if args.model_2d:
        out["detector2d"] = load_2d(args.model_2d_kind, path=args.model_2d)
    if args.model_3d:
        out["detector3d"] = load_3d("segments", path=args.model_3d)
    return out

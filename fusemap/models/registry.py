"""The models behind each branch, by name: what a detector worker's settings choose from.

>>> model = load_2d("instance2d", threads=2)            # our trained model (committed file)
>>> model = load_2d("maskrcnn", path="export.onnx")     # a user's torchvision Mask R-CNN export
>>> branch = load_3d("segments")                        # or "votenet"

Every 2D model has ``predict(rgb, depth) -> Instances2D``; every 3D method is a
:class:`fusemap.models.branch3d.Branch3D` with ``predict(depth, K, T_map_cam, rgb) -> Cuboids``.
A model's file is read when it is loaded, so choosing one never opens the others' (importing
the wrappers loads neither onnxruntime nor scipy: both wait until a model runs or segments).
"""

from __future__ import annotations

from pathlib import Path

from fusemap.models.branch3d import Branch3D
from fusemap.models.instance2d import DEFAULT_MODEL, Instance2DModel
from fusemap.models.maskrcnn import MaskRCNNModel
from fusemap.models.scaled import ScaledInput


def _instance2d(path, threads):
    return Instance2DModel(path or DEFAULT_MODEL, threads=threads)


def _maskrcnn(path, threads):
    if not path:
        raise ValueError("the maskrcnn model needs the path of an ONNX export (FUSEMAP_DETECTOR2D_MODEL_PATH)")
    return MaskRCNNModel(path, threads=threads)


MODELS_2D = {"instance2d": _instance2d, "maskrcnn": _maskrcnn}
METHODS_3D = ("segments", "votenet")


#: the widest frame each 2D model runs on by default (wider ones are shrunk): ours was trained at
#: 320x240, where its objects are the size it learned them at (at 640x480 its validation mask AP50
#: is 0.25 run as it is and 0.39 shrunk, docs/benchmarks.md); a Mask R-CNN export resizes itself
DEFAULT_MAX_WIDTH = {"instance2d": 320, "maskrcnn": 0}


def load_2d(name: str = "instance2d", path: str | Path | None = None, threads: int = 1,
            max_width: int | None = None):
    """The 2D model ``name`` (from ``path``, default its committed file), run on frames shrunk to
    at most ``max_width`` pixels wide (:class:`fusemap.models.scaled.ScaledInput`; None: the
    model's :data:`DEFAULT_MAX_WIDTH`, 0: every frame at its own size)."""
    if name not in MODELS_2D:
        raise ValueError(f"2D model must be one of {sorted(MODELS_2D)}, got {name!r}")
    model = MODELS_2D[name](path, threads)
    width = DEFAULT_MAX_WIDTH[name] if max_width is None else int(max_width)
    return ScaledInput(model, width) if width else model


def load_3d(method: str = "segments", path: str | Path | None = None, threads: int = 1):
    """The 3D branch with ``method`` (its model from ``path``, default the committed file)."""
    if method not in METHODS_3D:
        raise ValueError(f"3D method must be one of {METHODS_3D}, got {method!r}")
    return Branch3D(method=method, threads=threads, model_path=path)

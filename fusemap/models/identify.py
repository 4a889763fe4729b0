"""What an ONNX file is to FuseMap, and whether it fits: ``fusemap models identify FILE``.

A file is tried as each kind of model FuseMap runs, by the wrapper that would run it (the
wrappers refuse the wrong kind by its inputs and outputs): our 2D instance-segmentation net, a
torchvision Mask R-CNN export, the 3D branch's segment classifier, VoteNet-lite. The kind found
is then run once on a frame the caller gives (``fusemap models identify`` renders the synthetic
miniroom at 320x240) through the same code a detector worker uses; the file fits when that run
gives detections of the right shape.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path

from fusemap.models.branch3d import Branch3D
from fusemap.models.instance2d import Instance2DModel
from fusemap.models.maskrcnn import MaskRCNNModel, category_map
from fusemap.models.onnx_runtime import ModelError, load_session
from fusemap.types.classes import CLASS_LIST

KINDS = ("instance2d", "maskrcnn", "segments", "votenet")
# what a detector worker is told to run each kind (docs/configuration.md)
SETTINGS = {
    "instance2d": "FUSEMAP_DETECTOR2D_MODEL=instance2d FUSEMAP_DETECTOR2D_MODEL_PATH={path}",
    "maskrcnn": "FUSEMAP_DETECTOR2D_MODEL=maskrcnn FUSEMAP_DETECTOR2D_MODEL_PATH={path}",
    "segments": "FUSEMAP_DETECTOR3D_METHOD=segments FUSEMAP_POINTCLS_MODEL={path}",
    "votenet": "FUSEMAP_DETECTOR3D_METHOD=votenet FUSEMAP_VOTENET_MODEL={path}",
}


@dataclass
class Identity:
    path: str
    bytes: int
    sha256: str
    kind: str | None = None                     # one of KINDS, or None: not a model FuseMap runs
    branch: str | None = None                   # "2d" or "3d"
    fits: bool = False
    reason: str = ""                            # why it does not fit, or what the dry run gave
    inputs: dict = field(default_factory=dict)  # name -> shape as the file declares it
    outputs: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    classes: dict = field(default_factory=dict)  # its classes against ours
    settings: str = ""

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _wrapper(kind: str, path: Path):
    if kind == "instance2d":
        return Instance2DModel(path)
    if kind == "maskrcnn":
        return MaskRCNNModel(path)
    return Branch3D(method=kind, model_path=path)


def _classes(kind: str, model) -> dict:
    if kind == "instance2d":
        own = tuple(model.class_list)
        return {"count": len(own), "same_as_ours": own == CLASS_LIST,
                "not_ours": [c for c in own if c not in CLASS_LIST]}
    if kind == "maskrcnn":
        table = category_map(model.categories)
        ours = sorted({CLASS_LIST[int(i)] for i in table if i >= 0})
        named = [c for c in model.categories if c not in ("N/A", "__background__")]
        dropped = [c for c, i in zip(model.categories, table) if i < 0 and c not in ("N/A", "__background__")]
        return {"count": len(named), "mapped": len(named) - len(dropped), "ours_covered": ours,
                "ours_missing": [c for c in CLASS_LIST[:-1] if c not in ours], "dropped": dropped,
                "score_threshold": model.score_threshold}
    return {"count": len(CLASS_LIST), "same_as_ours": True}


def _dry_run(kind: str, model, frame) -> str:
    t0 = time.perf_counter()
    if kind in ("instance2d", "maskrcnn"):
        out = model.predict(frame.rgb, frame.depth)
        n = len(out)
        if out.probs.shape[1:] != (len(CLASS_LIST),):
            raise ModelError(model.path, f"its detections have {out.probs.shape[1]} class shares, FuseMap needs {len(CLASS_LIST)}")
    else:
        out = model.predict(frame.depth, frame.K, frame.T_map_cam, rgb=frame.rgb)
        n = len(out)
    h, w = frame.depth.shape
    return f"a {w}x{h} frame gave {n} detections in {1000 * (time.perf_counter() - t0):.0f} ms"


def identify(path, frame) -> Identity:
    """What ``path`` is (:class:`Identity`), run once on ``frame`` (a :class:`Frame`); never
    raises for a bad file, it says why."""
    p = Path(path)
    if not p.is_file():
        return Identity(str(p), 0, "", reason="no such file")
    data = p.read_bytes()
    ident = Identity(str(p), len(data), hashlib.sha256(data).hexdigest())
    try:
        session = load_session(p)
    except ModelError as e:
        ident.reason = e.problem
        return ident
    ident.inputs = {i.name: list(i.shape) for i in session.get_inputs()}
    ident.outputs = {o.name: list(o.shape) for o in session.get_outputs()}
    ident.metadata = dict(session.get_modelmeta().custom_metadata_map or {})
    refusals = []
    for kind in KINDS:
        try:
            model = _wrapper(kind, p)
        except (ModelError, ValueError) as e:
            refusals.append(f"{kind}: {getattr(e, 'problem', e)}")
            continue
        ident.kind, ident.branch = kind, "2d" if kind in ("instance2d", "maskrcnn") else "3d"
        ident.settings = SETTINGS[kind].format(path=p)
        ident.classes = _classes(kind, model)
        try:
            ident.reason = _dry_run(kind, model, frame)
            ident.fits = True
        except Exception as e:          # the dry run is the check: whatever stops it is the answer
            ident.reason = f"it loads as {kind} but a frame does not go through: {e}"
        return ident
    ident.reason = "an ONNX model, but of no kind FuseMap runs (" + "; ".join(refusals) + ")"
    return ident


def describe(ident: Identity) -> str:
    """The identity as lines a person reads."""
    lines = [f"file      {ident.path} ({ident.bytes} bytes, SHA-256 {ident.sha256[:16]}...)" if ident.sha256
             else f"file      {ident.path}"]
    if ident.kind is None:
        lines.append(f"kind      not a model FuseMap runs: {ident.reason}")
        return "\n".join(lines)
    lines.append(f"kind      {ident.kind} ({ident.branch.upper()} branch)")
    c = ident.classes
    if ident.kind == "maskrcnn":
        lines.append(f"classes   {c['count']} categories, {c['mapped']} mapped onto ours "
                     f"({len(c['ours_covered'])} of our 30 covered); the rest are dropped "
                     f"({', '.join(c['dropped'][:8])}{', ...' if len(c['dropped']) > 8 else ''})")
        if c["ours_missing"]:
            lines.append(f"          never detected: {', '.join(c['ours_missing'])}")
        lines.append(f"          detections under score {c['score_threshold']} are dropped")
    else:
        lines.append(f"classes   {c['count']}" + (", the same as FuseMap's" if c.get("same_as_ours") else
                                                  f", not FuseMap's: {c.get('not_ours')}"))
    lines.append(f"inputs    " + ", ".join(f"{k} {v}" for k, v in ident.inputs.items()))
    lines.append(f"fits      {'yes' if ident.fits else 'no'}: {ident.reason}")
    lines.append(f"run it    {ident.settings}")
    return "\n".join(lines)

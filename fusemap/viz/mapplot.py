"""The top-down picture of a map against its ground truth (``map.png``), drawn with matplotlib.

Every box is an outline in its class colour, never a fill, so a conference table does not hide
the chairs around it. Against a ground truth, :func:`fusemap.eval.evaluate` tells each map
object and each ground-truth object apart:

- **true positive**: the map object solid, over its ground-truth box drawn thin in grey;
- **false positive**: the map object dashed, fainter the less probable it is (an FP costs OMQ
  its probability, so the faint ones cost little);
- **missed** ground truth: dotted grey, with its class written beside it.

Two panels share the axes, so neither is a tangle: the left one shows what the map got right
and what it missed, the right one what it added. Without a ground truth there is one panel
with every object solid. A legend names the classes present and the kinds of line, a scale bar
gives metres, and the title says the scene, the mode and OMQ (TP / FP / FN).

Objects are the rows of ``GET /jobs/{id}/map/objects`` (``class``, ``probability``,
``centroid``, ``extent``, ``label_probs``); the ground truth is BenchBot's
``object_map_ground_truth`` document.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from fusemap.eval import evaluate
from fusemap.types.classes import CLASS_LIST
from fusemap.viz.palette import MISSED_HEX, class_hex

TP, FP, FN = "tp", "fp", "fn"
GT_MATCHED_HEX = "#b8b8b8"
PATH_HEX = "#f0a020"
PANEL_INCHES = 6.4              # width of one panel
LEGEND_INCHES = 2.9             # width of one column of the legend
LEGEND_ROW_INCHES = 0.175       # height of one legend entry at 8 pt
TOP_INCHES = 1.05               # title and subtitle above the panels
DPI = 120


@dataclass(frozen=True)
class Judged:
    """Each map object's kind (``tp`` or ``fp``; ``None`` without a ground truth), the
    ground-truth indices that were missed and those matched, and the scores."""

    kinds: list[str | None]
    missed: list[int] = field(default_factory=list)
    matched: dict[int, int] = field(default_factory=dict)      # map object index -> its ground truth index
    quality: dict[int, float] = field(default_factory=dict)    # map object index -> pairwise quality
    scores: dict | None = None


def results_document(objects: Sequence[Mapping], class_list: Sequence[str] = CLASS_LIST) -> dict:
    """The BenchBot ``object_map`` of the rows of ``/map/objects`` (same order)."""
    return {"objects": [{"label_probs": list(o["label_probs"]), "centroid": list(o["centroid"]),
                         "extent": list(o["extent"])} for o in objects], "class_list": list(class_list)}


def judge(objects: Sequence[Mapping], ground_truth: Mapping | None, class_list: Sequence[str] = CLASS_LIST) -> Judged:
    """TP / FP of each map object and the missed ground truth, by OMQ's own assignment."""
    if ground_truth is None:
        return Judged([None] * len(objects))
    r = evaluate(results_document(objects, class_list), dict(ground_truth))
    kinds = [FP] * len(objects)
    for p in r.pairs:
        kinds[p.proposal_index] = TP
    for i in r.group_members:                 # absorbed by a group ground truth: counted with it
        kinds[i] = TP
    return Judged(kinds, sorted(r.false_negatives), {p.proposal_index: p.gt_index for p in r.pairs},
                  {p.proposal_index: p.pairwise for p in r.pairs}, r.scores())


def _rect(ax, centroid, extent, **style):
    from matplotlib.patches import Rectangle  # lazy: matplotlib, drawing only (judge() and Judged need none)

    (cx, cy), (ex, ey) = centroid[:2], extent[:2]
    ax.add_patch(Rectangle((cx - ex / 2, cy - ey / 2), ex, ey, fill=False, **style))


def _area(o: Mapping) -> float:
    return float(o["extent"][0]) * float(o["extent"][1])


def _by_area(rows):
    """Largest first, so small boxes are drawn over large ones."""
    return sorted(rows, key=lambda io: -_area(io[1]))


def _bounds(objects, gt_objects, room, path) -> tuple[float, float, float, float]:
    """x0, x1, y0, y1 holding the room, every box and the camera path."""
    lo, hi = [], []
    if room is not None:
        lo.append(-np.asarray(room[:2], np.float64) / 2)
        hi.append(np.asarray(room[:2], np.float64) / 2)
    for o in list(objects) + list(gt_objects):
        c, e = np.asarray(o["centroid"][:2], np.float64), np.asarray(o["extent"][:2], np.float64)
        lo.append(c - e / 2)
        hi.append(c + e / 2)
    if path is not None and len(path):
        lo.append(np.min(path, axis=0))
        hi.append(np.max(path, axis=0))
    if not lo:
        return -1.0, 1.0, -1.0, 1.0
    lo, hi = np.min(lo, axis=0) - 0.2, np.max(hi, axis=0) + 0.2
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _setup_axes(ax, bounds, room, path, subtitle, ylabel: bool):
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar  # lazy: matplotlib, drawing only

    x0, x1, y0, y1 = bounds
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.grid(True, color="#eeeeee", linewidth=0.6)
    ax.set_axisbelow(True)
    ax.tick_params(labelsize=7, colors="#888888", length=2)
    ax.set_xlabel("x (m)", fontsize=8, color="#888888", labelpad=1)
    if ylabel:
        ax.set_ylabel("y (m)", fontsize=8, color="#888888", labelpad=1)
    ax.set_title(subtitle, fontsize=10, loc="left")
    for side in ax.spines.values():
        side.set_color("#dddddd")
    if room is not None:
        _rect(ax, (0.0, 0.0), room, edgecolor="#555555", linewidth=1.4, zorder=1)
    if path is not None and len(path):
        ax.plot(path[:, 0], path[:, 1], color=PATH_HEX, linewidth=1.0, alpha=0.8, zorder=1)
        ax.plot(path[0, 0], path[0, 1], marker="o", color=PATH_HEX, markersize=4, zorder=1)
    metres = next(m for m in (0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500) if m >= (x1 - x0) / 8)
    ax.add_artist(AnchoredSizeBar(ax.transData, metres, f"{metres:g} m", "upper right", pad=0.1, borderpad=0,
                                  sep=2, color="#222222", frameon=False, size_vertical=(y1 - y0) / 250,
                                  bbox_to_anchor=(1.0, -0.035), bbox_transform=ax.transAxes,
                                  fontproperties={"size": 8}))


def _draw_ground_truth(ax, gt_objects, indices, color_of=None):
    """Ground-truth boxes drawn thin, grey (or ``color_of(index)``)."""
    for i, o in _by_area([(i, gt_objects[i]) for i in indices]):
        color = (color_of(i) if color_of else None) or GT_MATCHED_HEX
        _rect(ax, o["centroid"], o["extent"], edgecolor=color, linewidth=0.8, zorder=2)


def _draw_missed(ax, gt_objects, indices):
    for i, o in _by_area([(i, gt_objects[i]) for i in indices]):
        _rect(ax, o["centroid"], o["extent"], edgecolor=MISSED_HEX, linewidth=1.8, linestyle=(0, (1, 1.2)), zorder=3)
        ax.annotate(o["class"], (o["centroid"][0], o["centroid"][1] + o["extent"][1] / 2), xytext=(0, 1.5),
                    textcoords="offset points", ha="center", va="bottom", fontsize=7, color="#444444", zorder=6)


def _draw_map(ax, objects, rows, kind, quality=None):
    """Map objects: true positives solid, thicker the better their pairwise quality; false
    positives dashed, and objects with nothing to judge them by solid, both fainter the less
    probable."""
    for i, o in _by_area([(i, objects[i]) for i in rows]):
        color = class_hex(o["class"])
        faded = 0.3 + 0.7 * float(np.clip(o.get("probability", 1.0), 0.0, 1.0))
        if kind == FP:
            _rect(ax, o["centroid"], o["extent"], edgecolor=color, linewidth=1.1, linestyle=(0, (4, 2)),
                  alpha=faded, zorder=4)
        elif kind == TP:
            q = 1.0 if quality is None else float(quality.get(i, 1.0))
            _rect(ax, o["centroid"], o["extent"], edgecolor=color, linewidth=0.9 + 1.8 * q, zorder=5)
        else:
            _rect(ax, o["centroid"], o["extent"], edgecolor=color, linewidth=1.3, alpha=faded, zorder=5)


def _legends(fig, x: float, objects, gt_objects, judged: Judged, room: bool, path: bool):
    from matplotlib.lines import Line2D  # lazy: matplotlib, drawing only

    n_map = Counter(o["class"] for o in objects)
    n_gt = Counter(o["class"] for o in gt_objects)
    classes = sorted(set(n_map) | set(n_gt), key=lambda c: (-(n_map[c] + n_gt[c]), c))
    class_handles = [Line2D([], [], color=class_hex(c), linewidth=3) for c in classes]
    if judged.scores is not None:
        labels = [f"{c}  ({n_map[c]} map / {n_gt[c]} true)" for c in classes]
        s = judged.scores
        kinds = [
            (Line2D([], [], color="#333333", linewidth=2.2), f"true positive ({s['TP']}): solid,"),
            (Line2D([], [], color="none"), "  thicker = higher pairwise quality"),
            (Line2D([], [], color=GT_MATCHED_HEX, linewidth=0.8), "its ground truth: thin grey, in its"),
            (Line2D([], [], color="none"), "  own class colour if the label is wrong"),
            (Line2D([], [], color="#333333", linewidth=1.1, linestyle=(0, (4, 2))),
             f"false positive ({s['FP']}): dashed,"),
            (Line2D([], [], color="none"), "  fainter = less probable"),
            (Line2D([], [], color=MISSED_HEX, linewidth=1.8, linestyle=(0, (1, 1.2))),
             f"missed ground truth ({s['FN']}): dotted"),
        ]
    else:
        labels = [f"{c}  ({n_map[c]})" for c in classes]
        kinds = [(Line2D([], [], color="#333333", linewidth=1.3), f"map object ({len(objects)}),"),
                 (Line2D([], [], color="none"), "  fainter = less probable")]
    if path:
        kinds.append((Line2D([], [], color=PATH_HEX, linewidth=1.0), "camera path (dot: start)"))
    if room:
        kinds.append((Line2D([], [], color="#555555", linewidth=1.4), "room walls"))
    height = fig.get_figheight()
    y = 1 - TOP_INCHES / height
    top = fig.legend([h for h, _ in kinds], [t for _, t in kinds], loc="upper left", bbox_to_anchor=(x, y),
                     fontsize=8, frameon=False, title="lines", title_fontsize=9, alignment="left",
                     handlelength=2.6, labelspacing=0.3, borderaxespad=0)
    y -= (len(kinds) + 1.6) * LEGEND_ROW_INCHES / height
    fig.legend(class_handles, labels, loc="upper left", bbox_to_anchor=(x, y), fontsize=8, frameon=False,
               title="classes (colour of the box)", title_fontsize=9, alignment="left", handlelength=2.0,
               labelspacing=0.3, borderaxespad=0, ncols=_class_columns(len(classes)))
    fig.add_artist(top)


def _class_columns(n_classes: int) -> int:
    return 1 if n_classes <= 20 else 2


def _legend_inches(n_classes: int) -> tuple[float, float]:
    """Width and height the legends need (9 lines of kinds at most)."""
    rows = 11 + 1.6 + 1 + -(-n_classes // _class_columns(n_classes))
    return LEGEND_INCHES * _class_columns(n_classes), rows * LEGEND_ROW_INCHES


def title_of(scene: str | None, mode: str | None, scores: Mapping | None, n_objects: int, n_gt: int | None,
             frames: int | None = None) -> str:
    """``office:5 · fused+propsel — OMQ 0.233 (TP 31, FP 9, FN 22)`` and a line of counts."""
    parts = [p for p in (scene, mode) if p]
    head = " · ".join(parts) if parts else "object map"
    if scores is not None:
        head += f" — OMQ {scores['OMQ']:.3f} (TP {scores['TP']}, FP {scores['FP']}, FN {scores['FN']})"
    tail = f"{n_objects} map objects" + (f", {n_gt} ground-truth objects" if n_gt is not None else "")
    if frames:
        tail += f", {frames} frames"
    return f"{head}\n{tail}"


def map_figure(objects: Sequence[Mapping], ground_truth: Mapping | None = None, *, scene: str | None = None,
               mode: str | None = None, room: tuple[float, float] | None = None, camera_path=None,
               frames: int | None = None, class_list: Sequence[str] = CLASS_LIST, judged: Judged | None = None):
    """The figure (see the module's description) and what was judged; ``room`` is the walls'
    (width, depth) centred on the origin, ``camera_path`` (N, 2) the camera's x, y. ``judged``
    (an evaluation made elsewhere, e.g. the API's, by the same indices) replaces :func:`judge`."""
    from matplotlib.figure import Figure  # lazy: matplotlib, drawing only; no pyplot: no GUI backend, no global state

    objects = list(objects)
    gt_objects = list(ground_truth["objects"]) if ground_truth is not None else []
    if judged is None or ground_truth is None:
        judged = judge(objects, ground_truth, class_list)
    path = None if camera_path is None else np.asarray(camera_path, np.float64).reshape(-1, 2)
    bounds = _bounds(objects, gt_objects, room, path)
    aspect = (bounds[3] - bounds[2]) / max(bounds[1] - bounds[0], 1e-9)

    n_panels = 2 if ground_truth is not None else 1
    pw = PANEL_INCHES
    ph = float(np.clip(pw * aspect, 2.5, 9.0))
    pw = ph / aspect if pw * aspect > ph + 1e-9 or pw * aspect < ph - 1e-9 else pw
    left, gap, top, bottom = 0.5, 0.25, TOP_INCHES, 0.55
    n_classes = len({o["class"] for o in objects} | {o["class"] for o in gt_objects})
    legend_w, legend_h = _legend_inches(n_classes)
    width = left + n_panels * pw + (n_panels - 1) * gap + 0.3 + legend_w
    height = max(top + ph + bottom, top + legend_h)
    fig = Figure(figsize=(width, height), dpi=DPI, facecolor="white")
    fig.suptitle(title_of(scene, mode, judged.scores, len(objects), len(gt_objects) if ground_truth is not None else None,
                          frames), fontsize=12, x=left / width, y=1 - 0.12 / height, ha="left", va="top")
    y = 1 - (top + ph) / height
    axes = [fig.add_axes([(left + k * (pw + gap)) / width, y, pw / width, ph / height]) for k in range(n_panels)]
    if ground_truth is not None:
        found, added = axes
        tp = [i for i, k in enumerate(judged.kinds) if k == TP]
        fp = [i for i, k in enumerate(judged.kinds) if k == FP]
        _setup_axes(found, bounds, room, path, f"found: {len(tp)} true positives over their ground truth, "
                                               f"{len(judged.missed)} missed", ylabel=True)
        by_gt = {g: i for i, g in judged.matched.items()}

        def wrong_label(g):
            i = by_gt.get(g)
            cls = gt_objects[g]["class"]
            return class_hex(cls) if i is not None and objects[i]["class"] != cls else None

        _draw_ground_truth(found, gt_objects, sorted(by_gt), wrong_label)
        _draw_map(found, objects, tp, TP, judged.quality)
        _draw_missed(found, gt_objects, judged.missed)
        _setup_axes(added, bounds, room, path, f"added: {len(fp)} false positives (ground truth in grey)",
                    ylabel=False)
        added.tick_params(labelleft=False)
        _draw_ground_truth(added, gt_objects, range(len(gt_objects)))
        _draw_map(added, objects, fp, FP)
    else:
        _setup_axes(axes[0], bounds, room, path, "map objects (no ground truth to compare with)", ylabel=True)
        _draw_map(axes[0], objects, range(len(objects)), None)
    _legends(fig, (left + n_panels * pw + (n_panels - 1) * gap + 0.3) / width, objects, gt_objects, judged,
             room is not None, path is not None and len(path) > 0)
    return fig, judged


def write_map_png(path: str | Path, objects: Sequence[Mapping], ground_truth: Mapping | None = None, **kwargs) -> Judged:
    """Draw :func:`map_figure` into a PNG at ``path``; what was judged (kinds, missed, scores)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # lazy: matplotlib, drawing only

    fig, judged = map_figure(objects, ground_truth, **kwargs)
    FigureCanvasAgg(fig)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, facecolor="white")
    return judged

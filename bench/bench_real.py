"""Every mode's map of a real recording, TUM RGB-D freiburg1_rpy, against a hand-built ground truth.

    python bench/bench_real.py --sequence DATA/rgbd_dataset_freiburg1_rpy [--step 12]
                               [--half in out] [--modes 3d fused+propsel] [--json FILE]
                               [--model-2d PATH [--model-2d-kind maskrcnn]] [--model-3d PATH]

The sequence (723 frames of a Kinect over an office desk, CC BY 4.0) is the user's download from
TUM's site; ``bench/real/fr1_rpy_ground_truth.json`` is its BenchBot ground truth, built by
``bench/real/ground_truth.py`` from hand-drawn boxes (docs/benchmarks.md says how). The sequence
is cut in two: the first half (``in``) is where settings may be chosen, the second (``out``) is
held out and only reported. For each half and mode: the map's object count, its classes, the
share of them of a desk's classes, its provenance (objects seen by the 2D branch only, the 3D
branch only, or both), whether it holds the monitors and the keyboard, and, for its objects
inside the ground truth's regions (where every object of our classes is annotated: the desk, the
chair and the person; ``scored``), OMQ against the ground truth and the expected calibration
error of the class shares of the objects OMQ paired. Every ``--step``-th frame is mapped (12: about 29 frames a half).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from choose_models import add_model_args, chosen_models  # noqa: E402
from machine import describe  # noqa: E402
from fusemap.eval import evaluate  # noqa: E402
from fusemap.eval.calibration import calibration_samples, expected_calibration_error  # noqa: E402
from fusemap.perception.modes import MODES  # noqa: E402
from fusemap.pipeline import Pipeline  # noqa: E402
from fusemap.sequence import open_sequence  # noqa: E402

GROUND_TRUTH = HERE / "real" / "fr1_rpy_ground_truth.json"
# What one finds on and around an office desk: a map of such a desk should be made of these.
DESK_CLASSES = frozenset({"tv", "laptop", "keyboard", "mouse", "cell phone", "book", "cup", "bottle",
                          "table", "chair", "person"})
MUST_HAVE = {"tv": 2, "keyboard": 1}          # both monitors and the keyboard (issue's goal)


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", required=True, help="the TUM RGB-D folder rgbd_dataset_freiburg1_rpy")
    ap.add_argument("--ground-truth", default=str(GROUND_TRUTH))
    ap.add_argument("--step", type=int, default=12, help="map every STEP-th frame (default 12)")
    ap.add_argument("--half", nargs="+", default=["in", "out"], choices=("in", "out"),
                    help="in: the first half (choose settings here); out: the held-out second half")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument("--json", default=None, metavar="FILE", help="write everything to FILE")
    ap.add_argument("--pictures", default=None, metavar="DIR",
                    help="write each half's fused+propsel map (or the last mode's) inside the ground truth's regions "
                         "over the ground truth, DIR/map_<half>.png")
    add_model_args(ap)
    args = ap.parse_args(argv)
    if args.step < 1:
        ap.error("--step must be at least 1")
    return args


def halves(n: int, step: int) -> dict[str, list[int]]:
    """Frame positions of each half, every ``step``-th."""
    return {"in": list(range(0, n // 2, step)), "out": list(range(n // 2, n, step))}


def provenance(object_map) -> collections.Counter:
    """How many of the map's objects the 2D branch alone, the 3D branch alone or both saw."""
    out = collections.Counter()
    for p in object_map.provenance().values():
        seen = {b for b, n in p["branch_counts"].items() if n > 0}
        out["both" if len(seen) > 1 else next(iter(seen), "none")] += 1
    return out


def inside(centroids: np.ndarray, regions) -> np.ndarray:
    """Which centroids (N, 3) lie in any of the regions (x0, y0, z0, x1, y1, z1)."""
    c = np.asarray(centroids, np.float64).reshape(-1, 3)
    r = np.asarray(regions, np.float64).reshape(-1, 6)
    return ((c[:, None, :] >= r[None, :, :3]) & (c[:, None, :] <= r[None, :, 3:])).all(axis=2).any(axis=1)


def scored_part(doc: dict, regions) -> dict:
    """The part of a BenchBot document (results or ground truth) whose objects lie in the regions."""
    keep = inside(np.array([o["centroid"] for o in doc["objects"]]), regions) if doc["objects"] else []
    return {**doc, "objects": [o for o, k in zip(doc["objects"], keep) if k]}


def summarise(object_map, gt_file: dict) -> dict:
    """One map against the ground truth, scored inside the ground truth's regions (where it is
    complete); the counts and classes are of the whole map."""
    objects = object_map.snapshot()
    labels = objects.label_names
    classes = collections.Counter(labels)
    regions = gt_file["regions"]
    gt = scored_part(gt_file["ground_truth"], regions)
    doc = scored_part(objects.object_map(), regions)
    result = evaluate(doc, gt)
    cal = expected_calibration_error(*calibration_samples(doc, gt, result))
    return {"objects": len(labels), "scored": len(doc["objects"]), "classes": dict(classes.most_common()),
            "desk_share": sum(n for c, n in classes.items() if c in DESK_CLASSES) / max(len(labels), 1),
            "has": {c: classes.get(c, 0) >= n for c, n in MUST_HAVE.items()},
            "provenance": dict(provenance(object_map)),
            "OMQ": result.OMQ, "TP": result.TP, "FP": result.FP, "FN": result.FN,
            "avg_spatial": result.avg_spatial, "avg_label": result.avg_label,
            "ECE": cal.ece, "label_accuracy": cal.accuracy}


def map_rows(object_map) -> list[dict]:
    """The map's objects as the map picture reads them (fusemap.viz.mapplot)."""
    objects = object_map.snapshot()
    return [{"class": n, "probability": float(q), "label_probs": p.tolist(), "centroid": c.tolist(), "extent": e.tolist()}
            for n, q, p, c, e in zip(objects.label_names, objects.label_probabilities, objects.probs,
                                     objects.centroids, objects.extents)]


def main(argv=None) -> int:
    args = parse_args(argv)
    seq = open_sequence(args.sequence)
    gt = json.loads(Path(args.ground_truth).read_text())
    print(f"machine: {describe()}")
    print(f"sequence {seq.name}: {len(seq)} frames, every {args.step}th mapped; "
          f"ground truth {Path(args.ground_truth).name} ({len(gt['ground_truth']['objects'])} objects)")
    pipe = Pipeline(modes=args.modes, **chosen_models(args))
    report = {"machine": describe(), "step": args.step, "halves": {}}
    for half in args.half:
        frames = halves(len(seq), args.step)[half]
        t0 = time.perf_counter()
        results = pipe.run((seq.frame(i) for i in frames), job=f"fr1_rpy:{half}")
        seconds = time.perf_counter() - t0
        rows = {m: summarise(results[m].map, gt) for m in args.modes}
        report["halves"][half] = {"frames": [frames[0], frames[-1], len(frames)], "seconds": seconds, "modes": rows}
        print(f"\nhalf '{half}' (frames {frames[0]}..{frames[-1]}, {len(frames)} mapped, {seconds:.0f} s)")
        print(f"{'mode':14s} {'OMQ':>6s} {'TP':>3s} {'FP':>4s} {'FN':>3s} {'ECE':>5s} {'objects':>7s} {'scored':>6s} {'desk':>5s} "
              f"{'tv>=2':>5s} {'kbd':>4s}  provenance            classes")
        for m, r in rows.items():
            prov = " ".join(f"{k} {v}" for k, v in sorted(r["provenance"].items()))
            cls = ", ".join(f"{c} {n}" for c, n in list(r["classes"].items())[:8])
            print(f"{m:14s} {r['OMQ']:6.3f} {r['TP']:3d} {r['FP']:4d} {r['FN']:3d} {r['ECE']:5.2f} {r['objects']:7d} {r['scored']:6d} "
                  f"{r['desk_share']:5.2f} {'yes' if r['has']['tv'] else 'no':>5s} "
                  f"{'yes' if r['has']['keyboard'] else 'no':>4s}  {prov:21s} {cls}", flush=True)
        if args.pictures:
            from fusemap.viz.mapplot import write_map_png

            mode = "fused+propsel" if "fused+propsel" in args.modes else args.modes[-1]
            Path(args.pictures).mkdir(parents=True, exist_ok=True)
            poses = [seq.frame(i).T_map_cam[:2, 3] for i in frames]
            rows = [o for o in map_rows(results[mode].map) if inside(np.array([o["centroid"]]), gt["regions"])[0]]
            write_map_png(Path(args.pictures) / f"map_{half}.png", rows, scored_part(gt["ground_truth"], gt["regions"]),
                          scene=f"{seq.name} ({half} half, inside the ground truth's regions)", mode=mode,
                          frames=len(frames), camera_path=poses)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

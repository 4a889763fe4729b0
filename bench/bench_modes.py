"""OMQ of every pipeline mode on a split's scenes (the paper's Table I), and where it goes.

    python bench/bench_modes.py [--split val|test] [--time day night] [--frames 60] [--size 320x240]
                                [--seed 0] [--scenes office:4 ...] [--modes 3d fused+propsel]
                                [--oracle-2d] [--breakdown] [--json FILE] [--unconfirmed drop|downweight]
                                [--model-2d PATH [--model-2d-kind maskrcnn]] [--model-3d PATH]

Each scene's sequence is rendered once per time of day; each frame goes through each detector
once and is fused and mapped once per mode (fusemap.pipeline). Prints OMQ per scene and mode,
the mean per mode and time of day with the night cost (day minus night), the sub-scores, the
expected calibration error of the maps' class shares (fusemap.eval.calibration), TP / FP / FN per scene, the average detection time per object (the paper's mu_T) and, with
``--breakdown``, where the false positives and misses are (fusemap.eval.breakdown).
``--oracle-2d`` replaces the 2D branch by the ground-truth instance masks
(fusemap.models.oracle2d), through the same Algorithm 1, fusion and mapper. ``--seed`` picks
the layout seed: 0 is the scenes as shipped; other seeds are layouts nobody tuned on. Choose
nothing on the test split (variation 5): tune on val.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from choose_models import add_model_args, chosen_models  # noqa: E402
from machine import describe  # noqa: E402
from fusemap.eval import evaluate  # noqa: E402
from fusemap.eval.breakdown import map_breakdown, tally  # noqa: E402
from fusemap.eval.calibration import calibration_samples, expected_calibration_error  # noqa: E402
from fusemap.perception.fusion import MODES  # noqa: E402
from fusemap.pipeline import Pipeline  # noqa: E402
from fusemap.sim.dataset import split_scenes  # noqa: E402
from fusemap.types.units import parse_size  # noqa: E402
from fusemap.sim.world import TIMES_OF_DAY, World  # noqa: E402

SUB_SCORES = ("avg_pairwise", "avg_label", "avg_spatial", "avg_fp_quality")
FP_TABLES = (("kind", "false positives by kind"), ("branch", "false positives by dominant branch"),
             ("bucket", "false positives by observations"), ("class", "false positives by class"))
FN_TABLES = (("class", "misses by class"), ("overlapped", "misses: did any proposal overlap them?"))
VALUE_NAMES = {"True": "overlapped", "False": "no proposal"}


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="val", choices=("train", "val", "test"))
    ap.add_argument("--time", nargs="+", default=list(TIMES_OF_DAY), choices=TIMES_OF_DAY)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--seed", type=int, default=0, help="layout seed (0: the scenes as shipped)")
    ap.add_argument("--scenes", nargs="+", default=None, help="a subset of the split's scenes")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument("--oracle-2d", action="store_true", help="ground-truth instance masks as the 2D branch")
    ap.add_argument("--breakdown", action="store_true", help="print the FP / FN breakdown tables")
    ap.add_argument("--json", default=None, metavar="FILE", help="write everything to FILE")
    ap.add_argument("--unconfirmed", default=None, choices=("drop", "downweight"))
    add_model_args(ap)
    args = ap.parse_args(argv)
    scenes = split_scenes(args.split)
    unknown = [s for s in args.scenes or () if s not in scenes]
    if unknown:
        ap.error(f"scenes {unknown} are not in the {args.split} split {scenes}")
    args.scenes = args.scenes or scenes
    args.width, args.height = parse_size(args.size)
    return args


def score_mode(object_map, gt: dict) -> dict:
    """OMQ of one mode's map and its breakdown (on the snapshot, so the indices line up)."""
    doc = object_map.object_map()
    result = evaluate(doc, gt)
    objects = object_map.snapshot()
    scored = result
    if len(objects) != len(doc["objects"]):      # a mapper whose document differs from its snapshot
        scored = evaluate(objects.object_map(), gt)
    conf, correct = calibration_samples(doc, gt, result)
    return {"result": result, "breakdown": map_breakdown(scored, objects, object_map.provenance(), gt),
            "calibration": (conf, correct)}


def run_scene(pipe: Pipeline, args, scene: str, time_of_day: str) -> dict:
    world = World.build(scene, args.seed, time_of_day)
    gt = world.ground_truth()
    frames = list(world.frames(args.frames, args.width, args.height))
    t0 = time.perf_counter()
    results = pipe.run(frames, job=f"{scene}:{time_of_day}")
    modes = {m: score_mode(results[m].map, gt) for m in args.modes}
    full = results[args.modes[-1]]
    return {"scene": scene, "time": time_of_day, "seconds": time.perf_counter() - t0, "modes": modes,
            "det_seconds": float(sum(full.stage_seconds.values())), "det_objects": max(full.fused, 1)}


def make_pipeline(args) -> Pipeline:
    fusion = {"unconfirmed": args.unconfirmed} if args.unconfirmed else {}
    models = chosen_models(args)
    if args.oracle_2d:
        from fusemap.models.oracle2d import Oracle2D
        models["detector2d"] = Oracle2D()
    return Pipeline(modes=args.modes, fusion=fusion, **models)


# -- printing ----------------------------------------------------------------------------------

def header(modes, first="scene") -> str:
    return f"{first:18s} " + " ".join(f"{m:>14s}" for m in modes)


def row(name: str, cells) -> str:
    return f"{name:18s} " + " ".join(f"{c:>14s}" for c in cells)


def print_scene_row(run: dict, modes) -> None:
    cells = [f"{run['modes'][m]['result'].OMQ:.3f}" for m in modes]
    print(row(f"{run['scene']} {run['time']}", cells) + f"   ({run['seconds']:.0f} s)", flush=True)


def mean_scores(runs, modes, time_of_day: str) -> dict:
    """{mode: {score: mean over the time's scenes}} (TP / FP / FN summed)."""
    chosen = [r for r in runs if r["time"] == time_of_day]
    out = {}
    for m in modes:
        res = [r["modes"][m]["result"] for r in chosen]
        out[m] = {k: float(np.mean([getattr(x, k) for x in res])) for k in ("OMQ",) + SUB_SCORES}
        out[m].update({k: int(sum(getattr(x, k) for x in res)) for k in ("TP", "FP", "FN")})
        samples = [r["modes"][m]["calibration"] for r in chosen]
        out[m]["ECE"] = expected_calibration_error(np.concatenate([c for c, _ in samples]),
                                                   np.concatenate([y for _, y in samples])).ece
    return out


def print_means(means: dict, modes, times) -> None:
    print()
    print(header(modes, "mean"))
    for t in times:
        for key in ("OMQ",) + SUB_SCORES:
            print(row(f"{key} {t}", [f"{means[t][m][key]:.3f}" for m in modes]))
        print(row(f"TP/FP/FN {t}", [f"{means[t][m]['TP']}/{means[t][m]['FP']}/{means[t][m]['FN']}" for m in modes]))
        print(row(f"ECE {t}", [f"{means[t][m]['ECE']:.3f}" for m in modes]))
    if "day" in means and "night" in means:
        print(row("night cost (OMQ)", [f"{means['day'][m]['OMQ'] - means['night'][m]['OMQ']:+.3f}" for m in modes]))


def print_counts(runs, modes) -> None:
    print()
    print(header(modes, "TP/FP/FN"))
    for r in runs:
        res = [r["modes"][m]["result"] for m in modes]
        print(row(f"{r['scene']} {r['time']}", [f"{x.TP}/{x.FP}/{x.FN}" for x in res]))


def print_tally(title: str, tallies: dict, modes, with_cost: bool) -> None:
    """One table: a row per value, a column per mode, cells ``n`` or ``n (cost)``."""
    values = sorted({v for m in modes for v in tallies[m]},
                    key=lambda v: (-sum(tallies[m].get(v, {"n": 0})["n"] for m in modes), v))
    print(f"\n{title}" + ("   [count (FP cost)]" if with_cost else "   [count]"))
    print(header(modes, ""))
    if not values:
        print("  (none)")
    for v in values:
        cells = []
        for m in modes:
            e = tallies[m].get(v, {"n": 0, "cost": 0.0})
            cells.append(f"{e['n']} ({e['cost']:.1f})" if with_cost else f"{e['n']}")
        print(row(VALUE_NAMES.get(v, v), cells))


def breakdown_tables(runs, modes, time_of_day: str) -> dict:
    """{"fp": {key: {mode: tally}}, "fn": {...}} over the time's scenes."""
    chosen = [r for r in runs if r["time"] == time_of_day]
    fps = {m: [x for r in chosen for x in r["modes"][m]["breakdown"]["false_positives"]] for m in modes}
    fns = {m: [x for r in chosen for x in r["modes"][m]["breakdown"]["misses"]] for m in modes}
    return {"fp": {k: {m: tally(fps[m], k) for m in modes} for k, _ in FP_TABLES},
            "fn": {k: {m: tally(fns[m], k) for m in modes} for k, _ in FN_TABLES}}


def print_breakdown(tables: dict, modes, time_of_day: str) -> None:
    print(f"\n=== breakdown, {time_of_day}, summed over the scenes ===")
    for key, title in FP_TABLES:
        print_tally(title, tables["fp"][key], modes, with_cost=True)
    for key, title in FN_TABLES:
        print_tally(title, tables["fn"][key], modes, with_cost=False)


def to_json(args, runs, means, tables) -> dict:
    return {"machine": describe(), "options": {k: v for k, v in vars(args).items()},
            "means": means, "breakdown": tables,
            "runs": [{"scene": r["scene"], "time": r["time"], "seconds": r["seconds"],
                      "modes": {m: {"result": v["result"].to_dict(), "breakdown": v["breakdown"]}
                                for m, v in r["modes"].items()}} for r in runs]}


def main(argv=None) -> int:
    args = parse_args(argv)
    modes = args.modes
    print(f"machine: {describe()}")
    print(f"split {args.split} (seed {args.seed}), {len(args.scenes)} scenes, {args.frames} frames per scene "
          f"at {args.width}x{args.height}, {' and '.join(args.time)}; fusion unconfirmed="
          f"{args.unconfirmed or 'default'}; 2D branch: {'ORACLE (ground-truth masks)' if args.oracle_2d else 'model'}")
    pipe = make_pipeline(args)
    print()
    print(header(modes, "OMQ"))
    runs = []
    for t in args.time:
        for scene in args.scenes:
            runs.append(run_scene(pipe, args, scene, t))
            print_scene_row(runs[-1], modes)
    means = {t: mean_scores(runs, modes, t) for t in args.time}
    print_means(means, modes, args.time)
    print_counts(runs, modes)
    mu = sum(r["det_seconds"] for r in runs) / sum(r["det_objects"] for r in runs)
    print(f"\nmu_T (seconds of detection and fusion per fused object, {modes[-1]}): {mu:.3f}")
    tables = {t: breakdown_tables(runs, modes, t) for t in args.time}
    if args.breakdown:
        for t in args.time:
            print_breakdown(tables[t], modes, t)
    if args.json:
        Path(args.json).write_text(json.dumps(to_json(args, runs, means, tables), indent=1))
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

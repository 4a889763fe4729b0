"""OMQ with every frame mapped against keyframes only (fusemap.perception.keyframes), on a split's
scenes, each rendered as a dense loop (a camera at video rate sees nearly the same view frame to
frame), side by side in one run.

    python bench/bench_keyframes.py [--split val|test] [--time day night] [--frames 60] [--dense 8]
                                    [--size 320x240] [--scenes office:4 ...]
                                    [--policy 0.05,5,1 --policy 0.1,10,2 ...]

Each scene's loop is rendered at ``--frames`` x ``--dense`` frames (a few centimetres and
degrees apart) and mapped once with every frame and once per ``--policy`` (translation metres,
rotation degrees, interval seconds, as ``options.fusion.keyframe_*``), ``fused+propsel``. Prints
per scene and policy the frames mapped and the OMQ, and the means, with the machine. Choose the
policy on val (variation 4); report on test (variation 5).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from choose_models import add_model_args, chosen_models  # noqa: E402
from machine import describe  # noqa: E402
from fusemap.eval import evaluate  # noqa: E402
from fusemap.pipeline import Pipeline  # noqa: E402
from fusemap.sim.dataset import split_scenes  # noqa: E402
from fusemap.sim.world import TIMES_OF_DAY, World  # noqa: E402
from fusemap.types.units import parse_size  # noqa: E402

MODE = "fused+propsel"


def policy(text: str) -> dict:
    """``T,R,I`` of ``--policy``: the fusion options of that keyframe policy."""
    try:
        t, r, i = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not TRANSLATION,ROTATION,INTERVAL (as 0.05,5,1)") from None
    return {"keyframe_translation": t, "keyframe_rotation": r, "keyframe_interval": i}


def name_of(p: dict) -> str:
    return f"{p['keyframe_translation']:g} m/{p['keyframe_rotation']:g} deg/{p['keyframe_interval']:g} s"


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="val", choices=("val", "test"))
    ap.add_argument("--time", nargs="+", default=["day"], choices=TIMES_OF_DAY)
    ap.add_argument("--frames", type=int, default=60, help="the loop's frames at the usual spacing")
    ap.add_argument("--dense", type=int, default=8, help="frames rendered per usual frame")
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--scenes", nargs="+", default=None)
    ap.add_argument("--policy", type=policy, action="append", default=None, metavar="T,R,I",
                    help="a keyframe policy: metres, degrees, seconds (default: 0.1,10,2, a live job's)")
    add_model_args(ap)
    args = ap.parse_args(argv)
    args.policy = args.policy or [policy("0.1,10,2")]
    args.width, args.height = parse_size(args.size)
    return args


def run_scene(scene: str, time_of_day: str, args, models: dict) -> dict:
    world = World.build(scene, 0, time_of_day)
    frames = list(world.frames(args.frames * args.dense, args.width, args.height))
    gt = world.ground_truth()
    row = {"scene": scene, "time": time_of_day, "frames": len(frames)}
    t0 = time.perf_counter()
    every = Pipeline(modes=[MODE], **models).run(frames, job=f"{scene}:all")[MODE]
    row["all"] = (every.frames, evaluate(every.map.object_map(), gt).OMQ, time.perf_counter() - t0)
    for p in args.policy:
        t0 = time.perf_counter()
        kept = Pipeline(modes=[MODE], fusion=p, **models).run(frames, job=f"{scene}:kf")[MODE]
        row[name_of(p)] = (kept.frames, evaluate(kept.map.object_map(), gt).OMQ, time.perf_counter() - t0)
    return row


def main(argv=None) -> int:
    args = parse_args(argv)
    print(f"machine: {describe()}")
    models = chosen_models(args)
    if "detector2d" not in models or "detector3d" not in models:      # loaded once, shared by every run
        from fusemap.models.registry import load_2d, load_3d
        models.setdefault("detector2d", load_2d())
        models.setdefault("detector3d", load_3d())
    scenes = args.scenes or split_scenes(args.split)
    columns = ["all"] + [name_of(p) for p in args.policy]
    print(f"\n{args.split if args.scenes is None else 'chosen'} scenes, {args.frames * args.dense} frames a loop "
          f"({args.dense}x {args.frames}), {args.width}x{args.height}, {MODE}; each column: frames mapped, OMQ")
    print(f"{'scene':12s} {'time':5s} " + " ".join(f"{c:>24s}" for c in columns))
    rows = []
    for tod in args.time:
        for scene in scenes:
            rows.append(run_scene(scene, tod, args, models))
            r = rows[-1]
            print(f"{scene:12s} {tod:5s} " + " ".join(f"{r[c][0]:>10d} {r[c][1]:6.3f} {r[c][2]:5.0f}s" for c in columns),
                  flush=True)
    for tod in args.time:
        mine = [r for r in rows if r["time"] == tod]
        means = {c: (np.mean([r[c][0] for r in mine]), np.mean([r[c][1] for r in mine])) for c in columns}
        print(f"{'mean':12s} {tod:5s} " + " ".join(f"{means[c][0]:>10.0f} {means[c][1]:6.3f}       " for c in columns)
              + "   OMQ lost: " + ", ".join(f"{c} {means['all'][1] - means[c][1]:+.3f}" for c in columns[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

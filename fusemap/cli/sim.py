"""``fusemap sim``: list the synthetic scenes, generate a sequence, draw a preview."""

from __future__ import annotations

import argparse
import sys

from fusemap.sequence import SequenceError
from fusemap.sequence.images import write_rgb
from fusemap.sim.generate import generate_sequence
from fusemap.types.units import parse_size
from fusemap.sim.scenes import SPLITS, all_scenes
from fusemap.sim.sensor import SENSOR_LOOKS
from fusemap.sim.world import World
from fusemap.viz.topdown import preview


def register(subparsers) -> None:
    p = subparsers.add_parser("sim", help="the synthetic RVSU-style world",
                              description="The synthetic world: five environments x five variations.")
    sub = p.add_subparsers(dest="sim_command", required=True, metavar="SUBCOMMAND")

    ls = sub.add_parser("list", help="list scenes with their split, time of day and object count")
    ls.add_argument("--seed", type=int, default=0, help="random seed of the layouts listed (default 0)")
    ls.set_defaults(func=run_list)

    gen = sub.add_parser("generate", help="render a scene's trajectory into a sequence folder")
    _scene_args(gen)
    gen.add_argument("--frames", type=int, default=None, help="frame count (default: one loop of the room)")
    gen.add_argument("--size", default="640x480", help="image size WIDTHxHEIGHT (default 640x480)")
    gen.add_argument("--out", required=True, help="output folder")
    gen.add_argument("--overwrite", action="store_true", help="replace a sequence already in --out")
    gen.add_argument("--quiet", action="store_true", help="no progress output")
    gen.set_defaults(func=run_generate)

    pre = sub.add_parser("preview", help="write a PNG with a few frames and a top-down ground-truth plot")
    _scene_args(pre)
    pre.add_argument("--out", required=True, help="output PNG file")
    pre.set_defaults(func=run_preview)


def _scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", required=True, help="environment:variation, as in office:2 (see 'fusemap sim list')")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0); (scene, seed) fixes the output")
    p.add_argument("--time", choices=("day", "night"), default=None,
                   help="time of day (default: odd variations day, even ones night)")
    p.add_argument("--sensor", choices=SENSOR_LOOKS, default="render",
                   help="the images' look: the renderer's own (default) or a Kinect's (depth noise and "
                        "dropouts, motion blur, exposure, vignetting, JPEG; docs/architecture.md)")
    p.add_argument("--clutter", action="store_true",
                   help="add background clutter (papers, cables, boxes, bags, cabinets, odds and ends) and worn "
                        "materials; the ground truth is the same")


def _fail(message: str) -> int:
    print(f"fusemap sim: error: {message}", file=sys.stderr)
    return 2


def run_list(args) -> int:
    split_of = {v: s for s, vs in SPLITS.items() for v in vs}
    print(f"{'scene':14s} {'split':6s} {'time':6s} {'objects':>7s} {'frames':>6s}  room (m)")
    for name in all_scenes():
        w = World.build(name, args.seed)
        print(f"{name:14s} {split_of[w.scene.variation]:6s} {w.time_of_day:6s} {len(w.objects):7d} "
              f"{w.default_frame_count():6d}  {w.room.width:.1f} x {w.room.depth:.1f} x {w.room.height:.1f}")
    return 0


def run_generate(args) -> int:
    try:
        size = parse_size(args.size)
        if args.frames is not None and args.frames < 1:
            raise ValueError(f"--frames must be at least 1, got {args.frames}")
        path = generate_sequence(args.scene, args.out, args.seed, args.frames, size, args.time,
                                 overwrite=args.overwrite, progress=not args.quiet, sensor=args.sensor,
                                 clutter=args.clutter)
    except (ValueError, SequenceError, OSError) as e:
        return _fail(str(e))
    print(path)
    return 0


def run_preview(args) -> int:
    try:
        world = World.build(args.scene, args.seed, args.time, args.sensor, args.clutter)
        write_rgb(args.out, preview(world))
    except (ValueError, OSError) as e:
        return _fail(str(e))
    print(args.out)
    return 0

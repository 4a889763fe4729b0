"""Seconds to generate a 100-frame 320x240 sequence of each environment (goal: <= 10 s).

    python bench/bench_sim.py [--scenes office:2 ...] [--frames 100] [--size 320x240]

Times the whole `generate_sequence` call (world build, rendering, PNG encoding, writing) and,
separately, rendering alone, so the share of file output is visible.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import open3d  # noqa: E402

from machine import describe  # noqa: E402
from fusemap.sim.generate import generate_sequence  # noqa: E402
from fusemap.types.units import parse_size  # noqa: E402
from fusemap.sim.world import World  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["miniroom:1", "house:2", "apartment:3", "office:2", "company:5"])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--size", default="320x240")
    args = ap.parse_args()
    width, height = parse_size(args.size)
    print(f"machine: {describe()}; numpy {np.__version__}, open3d {open3d.__version__}")
    print(f"{'scene':12s} {'objects':>7s} {'generate s':>10s} {'frames/s':>8s} {'render ms':>9s}")
    totals = []
    for scene in args.scenes:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            generate_sequence(scene, Path(tmp) / "seq", n_frames=args.frames, size=(width, height), progress=False)
            gen = time.perf_counter() - t0
        world = World.build(scene)
        poses, _ = world.trajectory(args.frames)
        world.renderer  # build the raycasting scene outside the timed loop
        t0 = time.perf_counter()
        for i in range(0, args.frames, 5):
            world.render(poses[i], width, height, i)
        render_ms = (time.perf_counter() - t0) / len(range(0, args.frames, 5)) * 1000
        totals.append(gen)
        print(f"{scene:12s} {len(world.objects):7d} {gen:10.2f} {args.frames / gen:8.1f} {render_ms:9.1f}")
    print(f"worst: {max(totals):.2f} s for {args.frames} frames at {width}x{height} (goal <= 10 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

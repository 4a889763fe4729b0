"""Angle error of "up" estimated from the data (fusemap.sequence.gravity).

    python bench/bench_gravity.py --split test [--frames 30] [--tilts 3] [--sensor kinect]
    python bench/bench_gravity.py --split val --grid        # choose PlaneParams (variation 4)
    python bench/bench_gravity.py --tum /work/data/rgbd_dataset_freiburg1_rpy [--max-frames 60]

Synthetic scenes (up known): every scene of the split (seed 0) is rendered at 320x240 along its
trajectory (``--frames`` evenly spaced, through the ``--sensor`` look), then the whole world is
tilted by ``--tilts`` random rigid transforms (tilt seed k: a yaw, then a tilt of 5-30° about a
random horizontal axis, and a translation of up to 2 m, applied to every pose); the true up is
the tilt applied to +z. Printed: the angle between the estimate and the true up per scene and
tilt, and the worst and mean. ``--grid`` runs the parameter grid on the split and prints each
setting's worst and mean error (choose on ``val``, report on ``test``).

TUM (up unknown): "up" from the planes of ``--max-frames`` frames spread over the sequence, and
from its ``accelerometer.txt``; after aligning the frames with the plane estimate, the
horizontal planes (the desk, the floor) fitted by least squares to their points and each
normal's angle to +z; and the angle between the accelerometer's and the planes' up.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from machine import describe  # noqa: E402
from fusemap.sequence import gravity as g  # noqa: E402
from fusemap.sim.dataset import split_scenes  # noqa: E402
from fusemap.sim.world import World  # noqa: E402
from fusemap.types.frame import Frame  # noqa: E402


def tilt(seed: int, max_deg: float = 30.0, min_deg: float = 5.0) -> np.ndarray:
    """A rigid 4x4 transform: yaw, then a tilt of min_deg..max_deg about a random horizontal
    axis, and a translation of up to 2 m per axis (drawn from ``seed``)."""
    rng = np.random.default_rng(1000 + seed)
    yaw = rng.uniform(-np.pi, np.pi)
    cy, sy = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    phi = rng.uniform(0, 2 * np.pi)
    axis = np.array([np.cos(phi), np.sin(phi), 0.0])
    ang = np.radians(rng.uniform(min_deg, max_deg))
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    Rt = np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx
    T = np.eye(4)
    T[:3, :3] = Rt @ Rz
    T[:3, 3] = rng.uniform(-2, 2, 3)
    return T


def tilted(frames: list[Frame], T: np.ndarray) -> list[Frame]:
    return [replace(f, T_map_cam=T @ f.T_map_cam) for f in frames]


def scene_frames(scene: str, n: int, sensor: str, size=(320, 240), cache: str | None = None) -> list[Frame]:
    """``n`` frames evenly along ``scene``'s trajectory; with ``cache`` (a folder) the depth and
    poses are kept in an .npz there and read back on the next run."""
    if cache:
        path = Path(cache) / f"{scene.replace(':', '_')}-{n}-{sensor}-{size[0]}x{size[1]}.npz"
        if path.is_file():
            z = np.load(path)
            return [Frame(int(i), float(s), np.zeros(d.shape + (3,), np.uint8), d, z["K"], T)
                    for i, s, d, T in zip(z["seq"], z["stamp"], z["depth"], z["pose"])]
    world = World.build(scene, 0, None, sensor)
    poses, stamps = world.trajectory()
    K = world.intrinsics(*size)
    picks = np.linspace(0, len(poses) - 1, n + 1)[:-1].round().astype(int)
    out = []
    for i in picks:
        r = world.render(poses[i], size[0], size[1], int(i))
        out.append(Frame(int(i), float(stamps[i]), r.rgb, r.depth, K, poses[i]))
    if cache:
        Path(cache).mkdir(parents=True, exist_ok=True)
        np.savez(path, seq=[f.seq for f in out], stamp=[f.stamp for f in out], K=K,
                 depth=np.stack([f.depth for f in out]), pose=np.stack([f.T_map_cam for f in out]))
    return out


def synthetic(args) -> None:
    t0 = time.time()
    scenes = {s: scene_frames(s, args.frames, args.sensor, cache=args.cache) for s in split_scenes(args.split)}
    print(f"rendered {sum(map(len, scenes.values()))} frames of {len(scenes)} {args.split} scenes "
          f"({args.sensor} look, 320x240) in {time.time() - t0:.0f} s")
    if args.grid:
        grid = list(itertools.product((4, 8), (1, 2, 3), (0.0, 0.5, 1.0)))
        print(f"{'step':>4} {'span':>4} {'walls':>5}  {'worst':>6} {'mean':>6}  (degrees, "
              f"{len(scenes)} scenes x {args.tilts} tilts)")
        for step, span, ww in grid:
            p = g.PlaneParams(step=step, span=span, wall_weight=ww)
            try:
                errs = [_error(fr, k, p) for fr in scenes.values() for k in range(args.tilts)]
            except g.GravityError as e:
                print(f"{step:>4} {span:>4} {ww:>5}  fails: {e}")
                continue
            print(f"{step:>4} {span:>4} {ww:>5}  {max(errs):6.2f} {np.mean(errs):6.2f}")
        return
    p = g.PlaneParams()
    print(f"PlaneParams: step {p.step}, span {p.span}, wall_weight {p.wall_weight}, cones "
          f"{p.cones_deg}")
    print(f"{'scene':<14} " + " ".join(f"tilt{k}(°)" for k in range(args.tilts)) + "   ms/frame   prior(°)")
    print("(prior: the worst error of the cameras' mean up alone, the coarse search's centre)")
    errs = []
    for scene, fr in scenes.items():
        row, t = [], time.time()
        for k in range(args.tilts):
            row.append(_error(fr, k, p))
        prior = max(_prior_error(fr, k) for k in range(args.tilts))
        ms = (time.time() - t) / args.tilts / len(fr) * 1000
        errs += row
        print(f"{scene:<14} " + " ".join(f"{e:9.2f}" for e in row) + f"   {ms:8.1f}   {prior:5.2f}")
    print(f"worst {max(errs):.2f}°, mean {np.mean(errs):.2f}°, median {np.median(errs):.2f}° "
          f"over {len(errs)} (scene, tilt)")


def _error(frames, k, params) -> float:
    T = tilt(k)
    est = g.up_from_planes(tilted(frames, T), params)
    return g.angle_deg(est.up, T[:3, :3] @ [0, 0, 1.0])


def _prior_error(frames, k) -> float:
    T = tilt(k)
    return g.angle_deg(g.camera_up_prior([T @ f.T_map_cam for f in frames]), T[:3, :3] @ [0, 0, 1.0])


def tum(args) -> None:
    from fusemap.sequence.tum import TumSequence
    seq = TumSequence(args.tum)
    t = time.time()
    frames = g.sample_frames(seq, args.max_frames)
    read = time.time() - t
    t = time.time()
    planes = g.up_from_planes(frames)
    dt = time.time() - t
    print(f"{seq.name}: {len(seq)} frames, {len(frames)} spread over it read in {read:.1f} s")
    print(f"planes: up {np.round(planes.up, 4)} ({g.angle_deg(planes.up, [0, 0, 1]):.2f}° from the "
          f"recording's z), {planes.support} normals, spread {planes.spread_deg:.1f}°, "
          f"{dt / len(frames) * 1000:.0f} ms/frame")
    acc = Path(args.tum) / "accelerometer.txt"
    if acc.is_file():
        imu = g.up_from_accelerometer(frames, *g.read_accelerometer(acc))
        print(f"imu:    up {np.round(imu.up, 4)} from {imu.support} frames' readings (spread "
              f"{imu.spread_deg:.1f}°): {g.angle_deg(imu.up, planes.up):.2f}° from the planes' up")
    R = planes.rotation
    aligned = [g.align_frame(f, R) for f in frames]
    print("after alignment, horizontal planes (least squares on their points):")
    for h, n, c in g.horizontal_planes(aligned):
        print(f"  height {h:6.3f} m, {c:7d} points, normal {np.round(n, 4)}: "
              f"{g.angle_deg(n, [0, 0, 1]):.2f}° from +z")
    raw = g.horizontal_planes(frames)
    print("before alignment (the recording's own z), for comparison:")
    for h, n, c in raw:
        print(f"  height {h:6.3f} m, {c:7d} points: {g.angle_deg(n, [0, 0, 1]):.2f}° from +z")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--split", default="test", choices=("val", "test"))
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--tilts", type=int, default=3)
    ap.add_argument("--sensor", default="kinect", choices=("render", "kinect"))
    ap.add_argument("--grid", action="store_true")
    ap.add_argument("--cache", default=None, help="a folder to keep the rendered frames in")
    ap.add_argument("--tum", default=None, help="a TUM sequence folder (fr1_rpy)")
    ap.add_argument("--max-frames", type=int, default=60)
    args = ap.parse_args()
    print(describe())
    if args.tum:
        tum(args)
    else:
        synthetic(args)


if __name__ == "__main__":
    main()

"""Poses from RGB-D odometry (fusemap.sequence.odometry), measured as the field does: ATE RMSE
(after a rigid Umeyama alignment, no scale) and RPE (translation and rotation over 1 s, TUM's
convention) against the ground truth, with ``evo`` when it is installed (requirements-train.txt)
and with our own Umeyama ATE always (the two printed side by side as a cross-check); then the
map's OMQ on the synthetic test scenes with the true, the noisy (fusemap.sim.pose_noise) and
the odometry-corrected poses; beside the streaming tracker's, the poses of the offline
refinement (``refine_poses``: a pose graph over the keyframes with loop closures) and their map.

    python bench/bench_odometry.py [--sequence /work/data/rgbd_dataset_freiburg1_rpy] [--first-half]
                                   [--step 1] [--split test] [--scenes miniroom:5 ...] [--frames 60]
                                   [--dense 16] [--size 320x240] [--no-omq] [--no-tum]
                                   [--set depth_ranges=[4,8] --set agreement_slack=0.05 ...]
                                   [--cache DIR] [--no-refine] [--refine radius=0.6 --refine far=0 ...]

TUM: every ``--step``-th frame of the whole sequence (``--first-half``: the first half, where
parameters are chosen). Synthetic: each scene's loop rendered at ``--dense`` times ``--frames``
frames for the odometry (it needs small steps), every ``--dense``-th frame mapped (day).
Choose nothing on the test split (variation 5) or the second half of fr1_rpy.

``--set NAME=VALUE`` passes a setting to :class:`RgbdOdometry` (the value read as JSON);
``--refine NAME=VALUE`` one to ``refine_poses`` (or its ``LoopCloser``); ``--no-refine`` measures
the streaming tracker alone. The refined columns: its ATE, the keyframes, the loop closures the
images agreed with and those the line process kept, and its cost in ms a frame (beside the
tracker's).
``--cache DIR`` keeps each synthetic scene's rendered loop there (its colour and depth images,
about 0.5 GB a scene at 320x240 and 960 frames) and reads it back on the next run, so comparing
odometry settings with ``--no-omq`` costs the odometry alone (about 100 s a scene on two cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from machine import describe  # noqa: E402
from fusemap.sequence import open_sequence  # noqa: E402
from fusemap.sequence.odometry import LoopCloser, RgbdOdometry, refine_poses  # noqa: E402
from fusemap.sim.dataset import split_scenes  # noqa: E402
from fusemap.sim.world import World  # noqa: E402
from fusemap.types.frame import Frame  # noqa: E402
from fusemap.types.units import parse_size  # noqa: E402

TUM_DEFAULT = Path("/work/data/rgbd_dataset_freiburg1_rpy")
# the settings --refine takes: refine_poses's own and its LoopCloser's
REFINE_SETTINGS = (set(inspect.signature(refine_poses).parameters)
                   | set(inspect.signature(LoopCloser).parameters)) - {"graph", "closer"}


def umeyama(src, dst) -> tuple[np.ndarray, np.ndarray]:
    """R (3, 3), t (3,) minimising |R src + t - dst| over the rows of src, dst (n, 3) (no scale)."""
    ms, md = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((dst - md).T @ (src - ms) / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    return R, md - R @ ms


def ate_rmse(est, gt) -> float:
    """Absolute trajectory error (m), RMSE of the positions after rigid alignment."""
    R, t = umeyama(est[:, :3, 3], gt[:, :3, 3])
    return float(np.sqrt(np.mean(np.sum((est[:, :3, 3] @ R.T + t - gt[:, :3, 3]) ** 2, axis=1))))


def rpe(est, gt, stamps, delta: float = 1.0) -> tuple[float, float]:
    """Relative pose error over ``delta`` seconds: RMSE translation (m) and rotation (deg)."""
    j = np.searchsorted(stamps, stamps + delta)
    i = np.nonzero(j < len(stamps))[0]
    if not len(i):
        return float("nan"), float("nan")
    j = j[i]
    e = np.einsum("nij,njk->nik", np.linalg.inv(np.einsum("nij,njk->nik", np.linalg.inv(gt[i]), gt[j])),
                  np.einsum("nij,njk->nik", np.linalg.inv(est[i]), est[j]))
    ang = np.degrees(np.arccos(np.clip((np.trace(e[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return float(np.sqrt(np.mean(np.sum(e[:, :3, 3] ** 2, axis=1)))), float(np.sqrt(np.mean(ang ** 2)))


def evo_numbers(est, gt, stamps):
    """(ATE RMSE, RPE translation RMSE over about 1 s) by evo, or None when evo is not installed."""
    try:
        from evo.core import metrics, sync  # noqa: F401
        from evo.core.trajectory import PoseTrajectory3D
    except ImportError:
        return None
    a = PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps)
    b = PoseTrajectory3D(poses_se3=list(est), timestamps=stamps)
    b.align(a, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((a, b))
    # evo's RPE takes its delta in frames (not seconds): the frames of one second
    per_second = max(1, int(round(1.0 / float(np.median(np.diff(stamps))))))
    rel = metrics.RPE(metrics.PoseRelation.translation_part, delta=per_second, delta_unit=metrics.Unit.frames,
                      all_pairs=False)
    rel.process_data((a, b))
    return ape.get_statistic(metrics.StatisticsType.rmse), rel.get_statistic(metrics.StatisticsType.rmse)


def run_tum(args) -> None:
    seq = open_sequence(args.sequence)
    n = len(seq) // 2 if args.first_half else len(seq)
    track = RgbdOdometry(keep_graph=not args.no_refine, **args.odometry)
    est, gt, stamps = [], [], []
    t0 = time.perf_counter()
    for i in range(0, n, args.step):
        f = seq.frame(i)
        est.append(track.track(f))
        gt.append(f.T_map_cam)
        stamps.append(f.stamp)
    secs = time.perf_counter() - t0
    est, gt, stamps = np.array(est), np.array(gt), np.array(stamps)
    rt, rr = rpe(est, gt, stamps)
    ev = evo_numbers(est, gt, stamps)
    part = "first half" if args.first_half else "whole sequence"
    print(f"\nTUM {seq.name} ({part}, every {args.step}. frame: {len(est)} of {len(seq)} frames; "
          f"{1000 * secs / len(est):.0f} ms a frame)")
    print(f"  ATE RMSE {ate_rmse(est, gt):.4f} m   RPE (1 s) {rt:.4f} m, {rr:.2f} deg   "
          f"keyframes {track.keyframes} (returned to {track.revisits} times), fallbacks {track.fallbacks}, "
          f"rejected {track.rejected}, lost {track.lost}")
    if not args.first_half:
        h = len(est) // 2      # the halves aligned on their own: the first chose the settings, the second is held out
        print(f"  ATE RMSE first half {ate_rmse(est[:h], gt[:h]):.4f} m, second half (held out) "
              f"{ate_rmse(est[h:], gt[h:]):.4f} m")
    print("  evo: " + ("not installed" if ev is None else f"ATE RMSE {ev[0]:.4f} m, RPE (1 s) {ev[1]:.4f} m"))
    if args.no_refine:
        return
    t0 = time.perf_counter()
    ref = refine_poses(track.graph, **args.refine)
    secs = time.perf_counter() - t0
    refined = ref.poses
    rt, rr = rpe(refined, gt, stamps)
    h = len(est) // 2
    print(f"  refined (pose graph over {ref.keyframes} keyframes, loop closures tried {ref.tried}, agreed "
          f"{ref.found}, kept {ref.kept}; {1000 * secs / len(est):.0f} ms a frame more): ATE RMSE "
          f"{ate_rmse(refined, gt):.4f} m   RPE (1 s) {rt:.4f} m, {rr:.2f} deg"
          + ("" if args.first_half else f"   first half {ate_rmse(refined[:h], gt[:h]):.4f} m, second half "
             f"{ate_rmse(refined[h:], gt[h:]):.4f} m"))


def rendered_loop(world: World, scene: str, poses, args):
    """The images of the loop's ``poses``: (i, rgb, depth, instance, semantic) a frame, rendered,
    or read from ``args.cache`` when that holds this scene at this size and frame count (and
    written there after rendering)."""
    n = len(poses)
    folder = None if args.cache is None else args.cache / f"{scene.replace(':', '_')}_{args.width}x{args.height}_{n}"
    if folder is not None and (folder / "done").exists():
        rgb, depth = np.load(folder / "rgb.npy", mmap_mode="r"), np.load(folder / "depth.npy", mmap_mode="r")
        instance, semantic = np.load(folder / "instance.npy"), np.load(folder / "semantic.npy")
        for i in range(n):
            mapped = i // args.dense if i % args.dense == 0 else None
            yield (i, np.array(rgb[i]), np.array(depth[i]), None if mapped is None else instance[mapped],
                   None if mapped is None else semantic[mapped])
        return
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        rgb = np.lib.format.open_memmap(folder / "rgb.npy", "w+", np.uint8, (n, args.height, args.width, 3))
        depth = np.lib.format.open_memmap(folder / "depth.npy", "w+", np.float32, (n, args.height, args.width))
        instance, semantic = [], []
    for i in range(n):
        out = world.render(poses[i], args.width, args.height, i)
        if folder is not None:
            rgb[i], depth[i] = out.rgb, out.depth
            if i % args.dense == 0:
                instance.append(out.instance)
                semantic.append(out.semantic)
        yield i, out.rgb, out.depth, out.instance, out.semantic
    if folder is not None:
        rgb.flush()
        depth.flush()
        np.save(folder / "instance.npy", np.array(instance))
        np.save(folder / "semantic.npy", np.array(semantic))
        (folder / "done").touch()


def run_scene(args, scene: str, pipe) -> dict:
    world = World.build(scene, 0, "day")
    dense = args.frames * args.dense
    poses, stamps = world.trajectory(dense)
    noisy = world.reported_trajectory(dense, "odometry")
    K = world.intrinsics(args.width, args.height)
    track = RgbdOdometry(keep_graph=not args.no_refine, **args.odometry)
    est, mapped = [], {"true": [], "noisy": [], "odometry": []}
    t0 = time.perf_counter()
    for i, rgb, depth, instance, semantic in rendered_loop(world, scene, poses, args):
        f = Frame(seq=i, stamp=float(stamps[i]), rgb=rgb, depth=depth, K=K, T_map_cam=noisy[i],
                  instance=instance, semantic=semantic)
        est.append(track.track(f))                      # corrects the noisy recording from its first pose on
        if i % args.dense == 0:
            for name, T in (("true", poses[i]), ("noisy", noisy[i]), ("odometry", est[-1])):
                mapped[name].append(Frame(seq=i // args.dense, stamp=f.stamp, rgb=f.rgb, depth=f.depth, K=K,
                                          T_map_cam=np.array(T), instance=f.instance, semantic=f.semantic))
    est = np.array(est)
    row = {"scene": scene, "ate_noisy": ate_rmse(noisy, poses), "ate_odometry": ate_rmse(est, poses),
           "rpe_odometry": rpe(est, poses, stamps)[0], "lost": track.lost,
           "ms_odometry": 1000 * (time.perf_counter() - t0) / len(est)}
    if not args.no_refine:
        t0 = time.perf_counter()
        ref = refine_poses(track.graph, **args.refine)
        row.update(ate_refined=ate_rmse(ref.poses, poses), keyframes=ref.keyframes, loops_found=ref.found,
                   loops_kept=ref.kept, ms_refined=1000 * (time.perf_counter() - t0) / len(est))
        mapped["refined"] = [dataclasses.replace(f, T_map_cam=np.array(ref.poses[f.seq * args.dense]))
                             for f in mapped["odometry"]]
    if pipe is not None:
        from fusemap.eval import evaluate
        gt = world.ground_truth()
        for name, frames in mapped.items():
            res = pipe.run(frames, job=f"{scene}:{name}")
            row[f"omq_{name}"] = evaluate(res["fused+propsel"].map.object_map(), gt).OMQ
    return row


def odometry_setting(text: str) -> tuple[str, object]:
    """``NAME=VALUE`` of ``--set``: (name, the value read as JSON, a list as a tuple)."""
    name, sep, value = text.partition("=")
    if not sep or not name.isidentifier():
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=VALUE")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        raise argparse.ArgumentTypeError(f"{text!r}: the value is not JSON (a number, or a list such as [4,8])") from None
    return name, tuple(parsed) if isinstance(parsed, list) else parsed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", type=Path, default=TUM_DEFAULT)
    ap.add_argument("--first-half", action="store_true")
    ap.add_argument("--step", type=int, default=1)
    ap.add_argument("--split", default="test", choices=("val", "test"))
    ap.add_argument("--scenes", nargs="+", default=None)
    ap.add_argument("--frames", type=int, default=60, help="frames mapped per scene")
    ap.add_argument("--dense", type=int, default=16, help="odometry frames per mapped frame")
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--no-omq", action="store_true")
    ap.add_argument("--no-tum", action="store_true")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", type=odometry_setting,
                    help="a setting of RgbdOdometry, the value as JSON (depth_ranges=[4,8], agreement_slack=0.05)")
    ap.add_argument("--refine", action="append", default=[], metavar="NAME=VALUE", type=odometry_setting,
                    help="a setting of refine_poses, the value as JSON (radius=0.3, min_agreement=0.6)")
    ap.add_argument("--no-refine", action="store_true", help="the streaming tracker's poses only")
    ap.add_argument("--cache", type=Path, default=None, help="keep the synthetic scenes' rendered loops here")
    args = ap.parse_args(argv)
    args.odometry = dict(args.set)
    args.refine = dict(args.refine)
    bad = sorted(set(args.refine) - REFINE_SETTINGS)
    if bad:
        ap.error(f"--refine: no setting {', '.join(bad)} (the settings: {', '.join(sorted(REFINE_SETTINGS))})")
    try:
        RgbdOdometry(**args.odometry)
    except (TypeError, ValueError) as e:
        ap.error(f"--set: {e}")
    args.width, args.height = parse_size(args.size)
    print(f"machine: {describe()}")
    if not args.no_tum:
        if args.sequence.exists():
            run_tum(args)
        else:
            print(f"\nno TUM sequence at {args.sequence} (download fr1_rpy from TUM and pass --sequence)")
    if args.no_synthetic:
        return 0
    pipe = None
    if not args.no_omq:
        from choose_models import chosen_models
        from fusemap.pipeline import Pipeline
        ns = argparse.Namespace(model_2d=None, model_2d_kind=None, model_3d=None)
        pipe = Pipeline(modes=["fused+propsel"], **chosen_models(ns))
    scenes = args.scenes or split_scenes(args.split)
    print(f"\nsynthetic scenes ({args.split if args.scenes is None else 'chosen'}), day, {args.frames * args.dense} frames of odometry, every {args.dense}. "
          f"mapped, {args.width}x{args.height}")
    refine = not args.no_refine
    print(f"{'scene':12s} {'ATE noisy':>10s} {'ATE odo':>10s} {'RPE odo':>10s} {'lost':>5s}"
          + (f" {'ATE refined':>11s} {'keyfr':>5s} {'loops':>5s} {'kept':>5s}" if refine else "")
          + f" {'ms odo':>6s}" + (f" {'ms ref':>6s}" if refine else "")
          + ("" if pipe is None else f" {'OMQ true':>9s} {'OMQ noisy':>9s} {'OMQ odo':>9s}")
          + (f" {'OMQ ref':>9s}" if pipe is not None and refine else ""))
    rows = []
    for scene in scenes:
        rows.append(run_scene(args, scene, pipe))
        print(_row(rows[-1]), flush=True)
    if len(rows) > 1:
        mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "scene"}
        print(_row({**mean, "scene": "mean"}))
    return 0


def _row(r: dict) -> str:
    """A scene's line of the table (the columns it has: refined and OMQ ones when measured)."""
    line = f"{r['scene']:12s} {r['ate_noisy']:10.4f} {r['ate_odometry']:10.4f} {r['rpe_odometry']:10.4f} {r['lost']:5.0f}"
    if "ate_refined" in r:
        line += f" {r['ate_refined']:11.4f} {r['keyframes']:5.0f} {r['loops_found']:5.0f} {r['loops_kept']:5.0f}"
    line += f" {r['ms_odometry']:6.0f}" + (f" {r['ms_refined']:6.0f}" if "ms_refined" in r else "")
    if "omq_true" in r:
        line += f" {r['omq_true']:9.3f} {r['omq_noisy']:9.3f} {r['omq_odometry']:9.3f}"
        line += f" {r['omq_refined']:9.3f}" if "omq_refined" in r else ""
    return line


if __name__ == "__main__":
    sys.exit(main())

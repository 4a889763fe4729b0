"""A live job fed as a camera feeds it: frames at the camera's rate through the local stack, the
map's lag behind the camera, the frames skipped, and its OMQ against the same frames mapped offline.

    OMP_NUM_THREADS=1 python bench/bench_live.py [--scene office:5] [--seconds 60] [--fps 30]
        [--size 640x480] [--loops 1] [--cache DIR] [--workers 1] [--no-offline]
        [--set FUSEMAP_LIVE_MAX_LAG=0.5 ...]

The scene's loop is rendered once into a sequence folder of ``--seconds`` x ``--fps`` frames
(kept in ``--cache`` for the next run) and read into memory as the frames' messages; then the
local stack (router, detector workers, fusion, mapper, source, API as separate processes, from
docker-compose.yml, with the live policy's defaults or ``--set``'s) gets a ``live`` job, and a
bridge publishes its frames at ``--fps`` in real time, each stamped with its camera time, then
its end-of-stream. ``--loops N`` drives the loop N times over (the camera comes back to where it
started, so the stream goes on seamlessly: 20 loops of 60 s are a 20-minute job). Measured in one
run on this machine:

- the lag of each frame mapped: from its publication to its map update (the mapper publishes one
  per frame integrated), as percentiles and the largest; and the camera's lead over the map, the
  age of the newest frame mapped, sampled every 0.1 s while the camera runs (the goal: under 1 s);
- the job's frame counts: sent, fused (mapped), skipped for no keyframe and for lag;
- the live map's OMQ, and the OMQ of every frame mapped offline in one process (the issue's
  reference: within 0.02), and of the keyframes alone offline;
- resident memory of every process of the stack, sampled every 5 s while the camera runs: at the
  end of the first loop (or of the first fifth of the stream), at the end, and the most.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("FUSEMAP_LOG_LEVEL", "WARNING")
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from bench_stack import Tap, free_port  # noqa: E402
from machine import describe, rss_mb  # noqa: E402
from fusemap.client import Client  # noqa: E402
from fusemap.eval import evaluate  # noqa: E402
from fusemap.pipeline import Pipeline  # noqa: E402
from fusemap.runtime.bridge import LiveBridge  # noqa: E402
from fusemap.runtime.bus import open_session  # noqa: E402
from fusemap.runtime.settings import CoordinatorSettings  # noqa: E402
from fusemap.runtime.stack import Stack, stack_bus  # noqa: E402
from fusemap.runtime.wire import frame_from_message, frame_message  # noqa: E402
from fusemap.sequence import open_sequence  # noqa: E402
from fusemap.sim.generate import generate_sequence  # noqa: E402
from fusemap.sim.world import World  # noqa: E402
from fusemap.types.units import parse_size  # noqa: E402
from proto import FrameMessage  # noqa: E402

MODE = "fused+propsel"


def live_policy(overrides: dict) -> dict:
    """The live policy the stack's coordinator will use: its defaults, then ``overrides``
    (``FUSEMAP_LIVE_*`` names)."""
    out = {}
    for name, field in CoordinatorSettings.model_fields.items():
        if name.startswith("live_"):
            out[f"FUSEMAP_{name.upper()}"] = str(field.default)
    out.update(overrides)
    return out


def rendered(args) -> Path:
    """The scene's loop as a sequence folder (rendered once, kept in ``--cache``)."""
    n = int(round(args.seconds * args.fps))
    name = f"{args.scene.replace(':', '_')}_{args.width}x{args.height}_{n}"
    folder = (args.cache or Path(tempfile.gettempdir()) / "fusemap-bench-live") / name
    if not (folder / "sequence.json").exists():
        t0 = time.perf_counter()
        print(f"rendering {n} frames at {args.width}x{args.height} into {folder} ...", flush=True)
        generate_sequence(args.scene, folder, 0, n, (args.width, args.height), "day", overwrite=True, progress=False)
        print(f"  {time.perf_counter() - t0:.0f} s", flush=True)
    return folder


def camera_messages(folder: Path, job: str) -> list[FrameMessage]:
    """The loop's frames as messages of the job (seq and stamp set as they are sent)."""
    return [frame_message(job, f) for f in open_sequence(folder)]


def feed(bridge: LiveBridge, loop: list[FrameMessage], loops: int, fps: float, sent_at: dict, tap: Tap,
         job: str, procs: dict) -> tuple[list, list]:
    """Publish ``loops`` times the loop's frames in real time at ``fps``, numbered on and stamped
    ``seq / fps`` seconds of camera time. Returns the camera's lead over the map (seconds), sampled
    every 0.1 s (now minus the publication time of the newest frame mapped), and the stack's
    resident memory ({process: MB}) every 5 s."""
    lead, memory, t0, next_lead, next_rss = [], [], time.perf_counter(), 0.0, 0.0
    for i in range(loops * len(loop)):
        m = dataclasses.replace(loop[i % len(loop)], seq=i, stamp=i / fps)
        due = t0 + i / fps
        while True:
            now = time.perf_counter()
            if now >= next_lead:
                next_lead = now + 0.1
                mapped = tap.latest_seq(job)
                if mapped is not None:
                    lead.append(now - sent_at[mapped])
            if now >= next_rss:
                next_rss = now + 5.0
                memory.append({name: rss_mb(p.pid) for name, p in procs.items()})
            if now >= due:
                break
            time.sleep(min(due - now, 0.005))
        sent_at[i] = time.perf_counter()
        bridge.send(m)
    memory.append({name: rss_mb(p.pid) for name, p in procs.items()})
    return lead, memory


def offline(loop: list[FrameMessage], loops: int, fps: float, gt: dict, fusion: dict | None) -> tuple[int, float]:
    """(frames mapped, OMQ) of the frames the camera sent, mapped in one process (``fusion``: a
    keyframe policy)."""
    frames = (frame_from_message(dataclasses.replace(loop[i % len(loop)], seq=i, stamp=i / fps))
              for i in range(loops * len(loop)))
    res = Pipeline(modes=[MODE], fusion=fusion).run(frames)[MODE]
    return res.frames, evaluate(res.map.object_map(), gt).OMQ


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="office:5")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--loops", type=int, default=1, help="times the camera drives the loop")
    ap.add_argument("--cache", type=Path, default=None, help="keep the rendered loop here")
    ap.add_argument("--workers", type=int, default=1, help="detector workers of each kind")
    ap.add_argument("--no-offline", action="store_true", help="skip the one-process reference maps")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="a FUSEMAP_LIVE_* setting of the stack's coordinator")
    args = ap.parse_args(argv)
    args.width, args.height = parse_size(args.size)
    overrides = dict(s.split("=", 1) for s in args.set)
    policy = live_policy(overrides)
    print(f"machine: {describe()}")
    print(f"scene {args.scene}, {args.seconds:g} s at {args.fps:g} frames/s, {args.size}, mode {MODE}; live policy: "
          + ", ".join(f"{k.removeprefix('FUSEMAP_LIVE_').lower()} {v}" for k, v in policy.items()), flush=True)
    folder = rendered(args)
    gt = World.build(args.scene, 0, "day").ground_truth()

    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        router = f"tcp/127.0.0.1:{free_port()}"
        stack = Stack(Path(tmp) / "stack", router=router, api_port=free_port(),
                      scale={"detector2d": args.workers, "detector3d": args.workers},
                      extra_env={"OMP_NUM_THREADS": "1", **policy})
        stack.start()
        try:
            stack.wait_healthy(240)
            tap = Tap(router)
            session = open_session(stack_bus(router, "bridge"))
            try:
                with Client(stack.url, timeout=60) as api:
                    created = api.create_job("live", MODE)
                    job = created.id
                    loop = camera_messages(folder, job)
                    n = args.loops * len(loop)
                    bridge = LiveBridge(session, job, created.bridge_token)
                    sent_at: dict[int, float] = {}
                    t0 = time.perf_counter()
                    lead, memory = feed(bridge, loop, args.loops, args.fps, sent_at, tap, job, stack.procs)
                    fed = time.perf_counter() - t0
                    bridge.end(n)
                    done = api.wait_for_job(job, timeout=600, poll=0.25)
                    doc = api.get_map(job)
            finally:
                session.close()
                tap.close()
        finally:
            stack.stop()

    lags = np.array([t - sent_at[seq] for seq, t in tap.first_updates(job).items() if seq in sent_at])
    fr = done.frames
    live_omq = evaluate(doc.model_dump(by_alias=True), gt).OMQ
    print(f"\nlive job {job}: {done.state.value}; {n} frames in {fed:.1f} s ({n / fed:.1f} frames/s sent)")
    print(f"  frames: sent {fr.sent}, mapped {fr.integrated}, skipped {fr.skipped} "
          f"(no keyframe {fr.skipped - fr.skipped_lag}, lag {fr.skipped_lag}), failed {fr.failed}")
    if len(lags):
        print(f"  lag of a mapped frame (publication to map update): median {np.median(lags):.3f} s, "
              f"p95 {np.percentile(lags, 95):.3f} s, max {lags.max():.3f} s")
    if lead:
        print(f"  the camera's lead over the map (age of the newest frame mapped, every 0.1 s): median "
              f"{np.median(lead):.3f} s, p95 {np.percentile(lead, 95):.3f} s, max {max(lead):.3f} s (goal < 1 s)")
    print(f"  OMQ live {live_omq:.3f}")
    if not args.no_offline:
        keyframes = {k: float(policy[f"FUSEMAP_LIVE_{k.upper()}"]) for k in
                     ("keyframe_translation", "keyframe_rotation", "keyframe_interval")}
        n_all, omq_all = offline(loop, args.loops, args.fps, gt, None)
        n_kf, omq_kf = offline(loop, args.loops, args.fps, gt, keyframes)
        print(f"  OMQ offline, every frame ({n_all}): {omq_all:.3f} (live {live_omq - omq_all:+.3f}; goal within 0.02); "
              f"keyframes only ({n_kf}): {omq_kf:.3f}")
    early = memory[min(len(memory) - 1, max(1, len(memory) // max(args.loops, 5)))]
    print("  resident memory (MB), after the first loop (or fifth) / at the end / the most: "
          + ", ".join(f"{k} {early[k]:.0f}/{memory[-1][k]:.0f}/{max(m[k] for m in memory):.0f}"
                      for k in sorted(memory[-1])))
    return 0


if __name__ == "__main__":
    sys.exit(main())

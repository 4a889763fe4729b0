"""The pipeline through the services against the same stages in one process, on one synthetic scene.

    OMP_NUM_THREADS=1 python bench/bench_stack.py [--scene office:5] [--frames 40] [--size 320x240]
        [--hires-size 640x480] [--hires-frames 20] [--workers 1 2] [--windows 1 4]

The scene is rendered once into sequence folders (``--size``, and ``--hires-size``), which both
sides read: the one-process pipeline (``fusemap.pipeline.Pipeline``) and the local stack (router,
detector workers, fusion, mapper, source, API as separate processes, started from
docker-compose.yml), whose jobs name the folder as a recorded sequence under the data volume.
Prints, measured in one run on this machine:

- for each worker count (that many detector2d and detector3d workers), frames/s end to end
  through the stack at each job window (frames in flight), from the first frame on the bus to the
  job's last map update (the completed map), in the default mode unless ``--mode``;
- beside each stack job, the same stages in one process on the same frames (reading, both
  branches, fusion, the map and its completion; run just before and just after the job, with the
  stack idle, and averaged), its frames/s, CPU seconds per frame and per-stage seconds per frame,
  so a ratio compares runs that saw the same load; at window 1 the services' time per frame
  against one process's (the goal: services add at most 5 %) and their CPU against its CPU;
- the per-stage mean seconds per frame inside the services, from the histograms of ``/metrics``
  (``frame_stage_seconds``, the change over the job), to find the slowest stage, and the bus time
  (fusion's wait minus the slower detector's own time);
- CPU seconds per frame of every process of the stack over each job (/proc);
- bytes per frame on each key, from subscribing to the keys during the job and summing the
  payload sizes (``frames``, ``fused``, ``map/updates``); the detectors' replies, which are query
  replies no subscriber sees, from the workers' ``reply_bytes_total`` counters;
- resident memory (VmRSS from /proc) of every process of the stack at the end;
- the same at ``--hires-size`` (window: the largest of ``--windows``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("FUSEMAP_LOG_LEVEL", "WARNING")
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from prometheus_client.parser import text_string_to_metric_families  # noqa: E402

from machine import describe, rss_mb  # noqa: E402
from fusemap.api_models import JobState  # noqa: E402
from fusemap.client import Client, JobTimeout  # noqa: E402
from fusemap.pipeline import Pipeline  # noqa: E402
from fusemap.runtime.bus import open_session  # noqa: E402
from fusemap.runtime.stack import Stack, stack_bus  # noqa: E402
from fusemap.sequence import open_sequence  # noqa: E402
from fusemap.sim.generate import generate_sequence  # noqa: E402
from fusemap.types.units import parse_size  # noqa: E402
from proto import MapUpdate, keys  # noqa: E402
from tests.conftest import free_port  # noqa: E402

KEYS = ("frames", "detections2d", "detections3d", "fused", "map/updates")


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process (all its threads) from /proc."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def busy_seconds() -> float:
    """CPU seconds the whole machine has been busy (all cores, /proc/stat)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return (sum(v[:8]) - v[3] - v[4]) / os.sysconf("SC_CLK_TCK")    # all but idle and iowait
    except (OSError, ValueError, IndexError):
        return float("nan")


class Tap:
    """The bench's own subscriber on the jobs' keys: arrival time and payload size of each sample,
    and when each frame's first map update came (the mapper publishes one per frame integrated)."""

    def __init__(self, router: str):
        self.session = open_session(stack_bus(router, "admin"))
        self.lock = threading.Lock()
        self.samples = defaultdict(list)            # (job, key) -> [(time, bytes)]
        self.updates = defaultdict(dict)            # job -> {seq: time of its first map update}
        self.subs = [self.session.declare_subscriber(k, self._on)
                     for k in (keys.ALL_JOB_FRAMES, keys.ALL_JOB_FUSED, keys.ALL_JOB_MAP_UPDATES)]

    def _on(self, sample) -> None:
        t = time.perf_counter()
        parts = str(sample.key_expr).split("/")    # fusemap/jobs/{job}/frames|fused|map/updates
        n = len(sample.payload) if sample.payload is not None else 0
        key = "/".join(parts[3:])
        seq = MapUpdate.decode(sample.payload.to_bytes()).seq if key == "map/updates" else None
        with self.lock:
            self.samples[(parts[2], key)].append((t, n))
            if seq is not None:
                self.updates[parts[2]].setdefault(seq, t)

    def of(self, job: str, key: str) -> list:
        with self.lock:
            return list(self.samples.get((job, key), []))

    def first_updates(self, job: str) -> dict:
        """seq -> when the job's first map update of that frame came."""
        with self.lock:
            return dict(self.updates.get(job, {}))

    def latest_seq(self, job: str) -> int | None:
        """The newest frame of the job with a map update so far (None before any)."""
        with self.lock:
            seqs = self.updates.get(job)
            return max(seqs) if seqs else None

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def scrape(api: Client) -> dict:
    """(service, metric sample name, stage) -> value, summed over the instances, from /metrics."""
    out = defaultdict(float)
    for fam in text_string_to_metric_families(api.metrics()):
        for s in fam.samples:
            if s.name.endswith(("_sum", "_count", "_total")):
                out[(s.labels.get("service"), s.name, s.labels.get("stage", ""))] += s.value
    return out


def stage_means(before: dict, after: dict) -> dict:
    """service:stage -> mean seconds per observation over what changed between two scrapes."""
    out = {}
    for (svc, name, stage), v in after.items():
        if name == "fusemap_frame_stage_seconds_sum":
            n = after.get((svc, "fusemap_frame_stage_seconds_count", stage), 0) - \
                before.get((svc, "fusemap_frame_stage_seconds_count", stage), 0)
            if n > 0:
                out[f"{svc}:{stage}"] = (v - before.get((svc, name, stage), 0.0)) / n
    return out


def run_job(api: Client, tap: Tap, source: str, mode: str, window: int, before: dict | None = None,
            procs: dict | None = None) -> dict:
    """One job through the stack: frames/s from the first frame on the bus to the last map update;
    with ``before`` (a scrape) the stages' means and the replies' bytes, with ``procs`` (name ->
    Popen) each process's CPU seconds per frame over the job."""
    cpu0 = {name: cpu_seconds(p.pid) for name, p in (procs or {}).items()}
    busy0, own0, wall0 = busy_seconds(), time.process_time(), time.perf_counter()
    job = api.create_job(source, mode, {"window": window}).id
    try:            # the times come from the bus; polling the API often would load a core
        s = api.wait_for_job(job, timeout=600, poll=0.25)
    except JobTimeout:
        raise RuntimeError(f"job {job} did not end in time") from None
    if s.state is not JobState.COMPLETED:
        raise RuntimeError(f"job {s.state.value}: {s.error}")
    frames, fused, updates = tap.of(job, "frames"), tap.of(job, "fused"), tap.of(job, "map/updates")
    n = len(frames)
    t0 = frames[0][0]
    t_end = max(t for t, _ in updates)
    out = {"job": job, "frames": n, "fps": n / (t_end - t0), "fused_fps": n / (max(t for t, _ in fused) - t0),
           "bytes": {"frames": sum(b for _, b in frames) / n, "fused": sum(b for _, b in fused) / n,
                     "map/updates": sum(b for _, b in updates) / n}}
    if procs:
        out["cpu"] = {name: (cpu_seconds(p.pid) - cpu0[name]) / n for name, p in procs.items()}
        ours = sum(cpu_seconds(p.pid) - cpu0[name] for name, p in procs.items()) + time.process_time() - own0
        out["others"] = (busy_seconds() - busy0 - ours) / (time.perf_counter() - wall0)
    if before is not None:
        after = scrape(api)
        out["stages"] = stage_means(before, after)
        for kind in ("detector2d", "detector3d"):
            name = "fusemap_reply_bytes_total"
            replies = after.get((kind, "fusemap_frames_inferred_total", ""), 0) - \
                before.get((kind, "fusemap_frames_inferred_total", ""), 0)
            if replies:
                sent = after.get((kind, name, ""), 0) - before.get((kind, name, ""), 0)
                out["bytes"][f"detections{kind[-2:]}"] = sent / replies
    return out


def one_process(pipe: Pipeline, path: Path, mode: str) -> dict:
    """The pipeline over the sequence, reading included: frames/s, CPU seconds per frame of this
    process, per-stage seconds per frame."""
    t0, c0, b0 = time.perf_counter(), time.process_time(), busy_seconds()
    res = pipe.run(open_sequence(path))[mode]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"fps": res.frames / wall, "cpu": cpu / res.frames, "stages": res.per_frame(),
            "others": (busy_seconds() - b0 - cpu) / wall}


def fmt_bytes(n: float) -> str:
    return f"{n / 1024:.1f} KiB" if n >= 1024 else f"{n:.0f} B"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="office:5")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--hires-size", default="640x480")
    ap.add_argument("--hires-frames", type=int, default=20, help="0: no high-resolution run")
    ap.add_argument("--mode", default="fused+propsel")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="detector workers of each kind")
    ap.add_argument("--windows", type=int, nargs="+", default=[1, 4], help="job windows (frames in flight)")
    ap.add_argument("--json", help="write every number to this file")
    args = ap.parse_args()
    print(f"machine: {describe()}")
    print(f"scene {args.scene}, {args.frames} frames at {args.size} (and {args.hires_frames} at {args.hires_size}), "
          f"mode {args.mode}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}", flush=True)
    report: dict = {"machine": describe(), "args": vars(args), "stack": []}

    with tempfile.TemporaryDirectory(prefix="bench-stack-") as tmp:
        seqs = Path(tmp) / "sequences"
        sizes = {"lo": (args.size, args.frames)}
        if args.hires_frames:
            sizes["hi"] = (args.hires_size, args.hires_frames)
        paths = {}
        for tag, (size, n) in sizes.items():
            t0 = time.perf_counter()
            paths[tag] = generate_sequence(args.scene, seqs / f"{tag}-{size}", 0, n, parse_size(size), "day",
                                           overwrite=True, progress=False)
            print(f"rendered {n} frames at {size} in {time.perf_counter() - t0:.1f} s", flush=True)

        pipe = Pipeline(modes=(args.mode,))
        pipe.run(list(open_sequence(paths["lo"]))[:3])                       # warm up the models
        ones = {tag: [] for tag in paths}                                     # one-process runs in order

        def reference(tag: str) -> dict:
            r = one_process(pipe, paths[tag], args.mode)
            ones[tag].append(r)
            print(f"  one process at {sizes[tag][0]}: {r['fps']:.2f} frames/s, CPU {r['cpu']:.4f} s/frame, "
                  f"others' load {r['others']:.2f} cores; "
                  + ", ".join(f"{k} {v:.4f}" for k, v in r["stages"].items()), flush=True)
            return r

        memory = {}
        for n in args.workers:
            root = Path(tmp) / f"stack-{n}"
            data = root / "volumes" / "data" / "bench"
            for tag, p in paths.items():
                shutil.copytree(p, data / p.name)
            router = f"tcp/127.0.0.1:{free_port()}"
            stack = Stack(root, router=router, api_port=free_port(), scale={"detector2d": n, "detector3d": n},
                          extra_env={"OMP_NUM_THREADS": "1"})
            t0 = time.perf_counter()
            stack.start()
            try:
                stack.wait_healthy(240)
                print(f"stack with {n} worker(s) of each kind healthy in {time.perf_counter() - t0:.0f} s", flush=True)
                tap = Tap(router)
                try:
                    with Client(stack.url, timeout=60) as api:
                        jobs = [("lo", w) for w in args.windows] + ([("hi", max(args.windows))] if "hi" in paths else [])
                        run_job(api, tap, f"bench/{paths['lo'].name}", args.mode, 4)      # warm up every worker
                        for tag, window in jobs:
                            # the same stages in one process just before and just after (stack idle)
                            before = ones[tag][-1] if ones[tag] and ones[tag][-1].get("after_stack") == n else reference(tag)
                            r = run_job(api, tap, f"bench/{paths[tag].name}", args.mode, window, scrape(api),
                                        stack.procs)
                            after = reference(tag)
                            after["after_stack"] = n
                            r.update(workers=n, window=window, size=sizes[tag][0],
                                     one_fps=(before["fps"] + after["fps"]) / 2,
                                     one_others=(before["others"] + after["others"]) / 2,
                                     one_cpu=(before["cpu"] + after["cpu"]) / 2)
                            report["stack"].append(r)
                            print(f"  stack at {r['size']} window {window}: {r['fps']:.2f} frames/s "
                                  f"(fused {r['fused_fps']:.2f}), CPU {sum(r['cpu'].values()):.4f} s/frame, "
                                  f"others' load {r['others']:.2f} cores", flush=True)
                finally:
                    tap.close()
                memory[n] = {name: rss_mb(p.pid) for name, p in stack.procs.items()}
            finally:
                stack.stop()
        report["memory_mb"] = memory
        report["one_process"] = ones

    print()
    print("frames/s end to end; one process = the same stages in one process, the mean of the runs just "
          "before and after; CPU = seconds per frame, all processes; others = cores busy with other work "
          "meanwhile (stack, one process)")
    print(f"{'workers of each kind':>20s} {'size':>8s} {'window':>6s} {'frames/s':>8s} {'one process':>11s} "
          f"{'ratio':>6s} {'CPU':>7s} {'CPU one':>7s} {'others':>11s}")
    for r in report["stack"]:
        print(f"{r['workers']:20d} {r['size']:>8s} {r['window']:6d} {r['fps']:8.2f} {r['one_fps']:11.2f} "
              f"{r['fps'] / r['one_fps']:5.2f}x {sum(r['cpu'].values()):7.4f} {r['one_cpu']:7.4f} "
              f"{r['others']:5.2f} {r['one_others']:5.2f}")
    for r in report["stack"]:
        if r["window"] == 1:
            t = r["one_fps"] / r["fps"]
            print(f"window 1, {r['workers']} worker(s) of each kind, {r['size']}: the services take {t:.3f}x the "
                  f"one-process time per frame ({100 * (t - 1):+.1f}%; goal <= +5%), "
                  f"{sum(r['cpu'].values()) / r['one_cpu']:.2f}x its CPU")
    print()
    print("mean seconds per frame inside the services (/metrics frame_stage_seconds over each job):")
    for r in report["stack"]:
        print(f"  {r['workers']} worker(s), {r['size']}, window {r['window']}: "
              + ", ".join(f"{k} {v:.4f}" for k, v in sorted(r.get("stages", {}).items())))
    for r in report["stack"]:
        st = r.get("stages", {})
        if r["window"] == 1 and "fusion:wait" in st:
            det = max(st.get("fusion:detector2d", 0.0), st.get("fusion:detector3d", 0.0))
            print(f"  bus time per frame, {r['workers']} worker(s), window 1 (fusion's wait minus the slower "
                  f"detector's own time): {1000 * (st['fusion:wait'] - det):.1f} ms")
    print()
    print("CPU seconds per frame of each process over each job (/proc):")
    for r in report["stack"]:
        cpu = r.get("cpu", {})
        print(f"  {r['workers']} worker(s), {r['size']}, window {r['window']}: "
              + ", ".join(f"{k} {v:.4f}" for k, v in cpu.items()) + f"; all {sum(cpu.values()):.4f}")
    print()
    print("bytes per frame on each key:")
    for r in report["stack"]:
        if r["workers"] == args.workers[0] and r["window"] == max(args.windows):
            print(f"  {r['size']}: " + ", ".join(f"{k} {fmt_bytes(r['bytes'][k])}" for k in KEYS if k in r["bytes"]))
    print()
    for n, mem in memory.items():
        print(f"resident memory at the end, {n} worker(s) of each kind (MB): "
              + ", ".join(f"{k} {v:.0f}" for k, v in mem.items()))
    lo = [r["fps"] for r in report["stack"] if r["size"] == args.size]
    hi = [r["fps"] for r in report["stack"] if r["size"] == args.hires_size]
    print(f"goals: >= 15 frames/s at {args.size}: best {max(lo, default=float('nan')):.2f}"
          + (f"; >= 5 frames/s at {args.hires_size}: best {max(hi):.2f}" if hi else ""))
    print(f"machine at the end: {describe()}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

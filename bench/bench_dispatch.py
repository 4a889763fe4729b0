"""Does the dispatcher scale out when the workers are not CPU-bound?

    python bench/bench_dispatch.py [--delay 0.1] [--workers 4] [--seconds 6] [--mixed 0.05,0.05,0.2,0.2]

A detector worker on a GPU spends its time off this host's CPU. This benchmark stands one in
with a worker that takes a fixed time per frame asleep (``time.sleep``): a test double, used only
here. Everything else is the real path: a zenoh router as its own process on a free loopback
port (multicast scouting off, as every FuseMap session), each worker its own process built on
``fusemap.runtime.service.Worker`` (its liveliness token, its ``.../infer`` queryable, one frame
at a time on its worker thread, the frame decoded and checked as the real workers do), and the
fusion service's :class:`fusemap.runtime.dispatch.Dispatcher` sending real FrameMessages to them.

Prints, measured in one run on this machine:
- frames per second through 1, 2, ... N workers of ``--delay`` seconds each (workers are added
  one at a time), and the speed-up over one worker (the goal: 1 -> 4 workers >= 3.6x);
- a mixed run of fast and slow workers (``--mixed``, seconds per frame of each): the share of
  the frames each worker answered against the share its speed would give it (1/delay over the
  sum of 1/delay).

Throughput is the rate of the replies that arrived in a ``--seconds`` window (from the first to
the last of them), after a warm-up, while a feeder keeps the dispatcher's queue full (``submit``
blocks at its 64 pending requests).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from machine import describe  # noqa: E402
from tests.conftest import free_port  # noqa: E402
from fusemap.runtime.bus import BusConfig, open_session, wait_for  # noqa: E402
from fusemap.runtime.dispatch import Dispatcher  # noqa: E402
from fusemap.runtime.stack import wait_router  # noqa: E402

KIND = "detector2d"


# -- the worker stand-in (a process of its own) ----------------------------------------------------
def serve(router: str, name: str, delay: float) -> None:
    """One stand-in worker: the real Worker base with an ``infer`` that sleeps ``delay`` seconds
    (off the CPU, as a GPU worker waits for its device) and answers with its own name."""
    from fusemap.runtime.service import Worker
    from fusemap.runtime.settings import DetectorSettings, load
    import fusemap.runtime.wire  # noqa: F401  the frame decoding's modules, loaded before the token (as a real worker's)

    class SleepingWorker(Worker):
        name = KIND
        settings_class = DetectorSettings

        def infer(self, job: str, frame) -> tuple[bytes, float]:
            time.sleep(delay)
            return self.instance.encode(), delay

    w = SleepingWorker(load(DetectorSettings, instance=name), bus=BusConfig("client", [router]))
    print("ready", flush=True)
    w.run_forever()                  # until SIGTERM; closes its session


# -- the benchmark ---------------------------------------------------------------------------------
def frame_payload(width: int, height: int) -> bytes:
    """One valid FrameMessage of noise at width x height (depth 1-4 m), encoded once."""
    from proto import FrameMessage

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    depth = rng.integers(1000, 4000, (height, width), dtype=np.uint16)
    f = 0.9 * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], np.float64)
    return FrameMessage("bench", 0, 0.0, rgb, depth, K, np.eye(4)).encode()


class Processes:
    """The router and the workers as child processes; every one is stopped at the end."""

    def __init__(self, router: str):
        self.router = router
        self.env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                    "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"), "FUSEMAP_LOG_LEVEL": "WARNING"}
        self.procs: dict[str, subprocess.Popen] = {}

    def start_router(self) -> None:
        self.procs["router"] = subprocess.Popen(
            [sys.executable, "-m", "fusemap.runtime.router", self.router], env=self.env, cwd=REPO,
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        wait_router(self.router, self.procs["router"], 30.0)

    def start_worker(self, name: str, delay: float) -> None:
        p = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--serve", name, str(delay),
                              "--router", self.router], env=self.env, cwd=REPO,
                             stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True)
        self.procs[name] = p
        line = p.stdout.readline()
        if line.strip() != "ready":
            raise RuntimeError(f"worker {name} did not start (exit code {p.poll()})")

    def stop(self, name: str) -> None:
        p = self.procs.pop(name)
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if p.stdout:
            p.stdout.close()

    def stop_workers(self) -> None:
        for name in [n for n in self.procs if n != "router"]:
            self.stop(name)

    def stop_all(self) -> None:
        self.stop_workers()
        if "router" in self.procs:
            self.stop("router")


def measure(session, payload: bytes, workers: list[str], seconds: float, warmup: float,
            inflight: int) -> tuple[float, dict[str, int], dict]:
    """Frames per second through the live ``workers`` and the replies each gave, in a window of
    ``seconds`` after ``warmup``, with a feeder keeping the dispatcher's queue full."""
    d = Dispatcher(session, KIND, timeout=30, max_in_flight=inflight)
    done: list[tuple[float, bytes]] = []
    lock = threading.Lock()
    stop = threading.Event()

    def record(fut) -> None:
        if fut.exception() is None:
            with lock:
                done.append((time.perf_counter(), fut.result()))

    def feed() -> None:
        while not stop.is_set():
            try:
                d.submit(payload).add_done_callback(record)
            except RuntimeError:         # closed
                return

    try:
        if not wait_for(lambda: d.workers == sorted(workers), 15):
            raise RuntimeError(f"the dispatcher sees workers {d.workers}, expected {sorted(workers)}")
        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        t0 = time.perf_counter() + warmup
        t1 = t0 + seconds
        time.sleep(warmup + seconds)
        stop.set()
        with lock:
            window = [(t, w) for t, w in done if t0 <= t < t1]
        stats = dict(d.stats)
    finally:
        d.close()                        # fails what is still queued; the feeder's submit raises
    feeder.join(timeout=5)
    per_worker: dict[str, int] = {w: 0 for w in workers}
    for _, w in window:
        name = w.decode()
        per_worker[name] = per_worker.get(name, 0) + 1
    # replies per second between the window's first and last reply (no rounding to whole frames)
    times = [t for t, _ in window]
    fps = (len(times) - 1) / (max(times) - min(times)) if len(times) > 1 else 0.0
    return fps, per_worker, stats


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--delay", type=float, default=0.1, help="seconds per frame of each worker in the scaling runs")
    ap.add_argument("--workers", type=int, default=4, help="scaling runs with 1..N workers")
    ap.add_argument("--seconds", type=float, default=6.0, help="measured window of each run")
    ap.add_argument("--warmup", type=float, default=2.0, help="seconds before the window opens")
    ap.add_argument("--mixed", default="0.05,0.05,0.2,0.2",
                    help="seconds per frame of each worker of the mixed run (empty: no mixed run)")
    ap.add_argument("--size", default="320x240", help="frame size WxH (the demo's)")
    ap.add_argument("--inflight", type=int, default=2, help="requests in flight per worker (FUSEMAP_WORKER_INFLIGHT)")
    ap.add_argument("--serve", nargs=2, metavar=("NAME", "DELAY"), help=argparse.SUPPRESS)
    ap.add_argument("--router", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve:
        serve(args.router, args.serve[0], float(args.serve[1]))
        return 0

    width, height = (int(v) for v in args.size.lower().split("x"))
    payload = frame_payload(width, height)
    print(f"machine: {describe()}")
    print(f"frames {width}x{height} ({len(payload) / 1e6:.2f} MB each), {args.inflight} in flight per worker, "
          f"{args.seconds:g} s window after {args.warmup:g} s warm-up")
    procs = Processes(f"tcp/127.0.0.1:{free_port()}")
    session = None
    ok = True
    try:
        procs.start_router()
        session = open_session(BusConfig("client", [procs.router]))

        print(f"\nscaling: workers of {args.delay * 1000:g} ms per frame (ideal {1 / args.delay:g} frames/s each)")
        print("| workers | frames/s | speed-up | ideal | per worker |")
        print("|---|---|---|---|---|")
        names: list[str] = []
        base = None
        for n in range(1, args.workers + 1):
            names.append(f"w{n}")
            procs.start_worker(names[-1], args.delay)
            fps, per, _ = measure(session, payload, names, args.seconds, args.warmup, args.inflight)
            base = base or fps
            print(f"| {n} | {fps:.1f} | {fps / base:.2f}x | {n}x | "
                  f"{' / '.join(str(per[w]) for w in names)} |", flush=True)
            last = fps / base
        if args.workers >= 4:
            verdict = "meets" if last >= 3.6 else "MISSES"
            ok = last >= 3.6
            print(f"1 -> {args.workers} workers: {last:.2f}x ({verdict} the goal of >= 3.6x for 4)")
        procs.stop_workers()

        delays = [float(v) for v in args.mixed.split(",") if v.strip()]
        if delays:
            mixed = [f"m{i + 1}" for i in range(len(delays))]
            for name, delay in zip(mixed, delays):
                procs.start_worker(name, delay)
            fps, per, _ = measure(session, payload, mixed, args.seconds, args.warmup, args.inflight)
            speed = {name: 1 / delay for name, delay in zip(mixed, delays)}
            total = sum(per.values()) or 1
            print(f"\nmixed: {len(delays)} workers, {fps:.1f} frames/s (ideal {sum(speed.values()):.1f})")
            print("| worker | ms per frame | frames | share | share by speed |")
            print("|---|---|---|---|---|")
            for name, delay in zip(mixed, delays):
                print(f"| {name} | {delay * 1000:g} | {per[name]} | {per[name] / total:.1%} | "
                      f"{speed[name] / sum(speed.values()):.1%} |")
    finally:
        if session is not None:
            session.close()
        procs.stop_all()
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

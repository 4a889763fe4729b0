"""Do fusion and the mapper scale out when jobs are partitioned over several instances?

    python bench/bench_partition.py [--instances 1 2 4] [--jobs 8] [--frames 48] [--size 64x48]
        [--delay 0.1] [--threads 2] [--window 4] [--workers 16] [--workers-per-process 4]
        [--repeat 1] [--json FILE]

Issue 31: many robots at once, each job fused by one fusion instance and mapped by one mapper
instance that the coordinator chose (least loaded). With detector workers that take a fixed time
per frame (on a GPU their time is spent off this host's CPU), one fusion instance is bound by how
many frames it fuses at once (``FUSEMAP_FUSION_THREADS``, ``--threads``) over the workers'
latency; N instances should fuse N times as many. The detectors are stood in here (a test double,
used only here, as ``bench/bench_dispatch.py`` does): the real
:class:`fusemap.runtime.service.Worker` base (its liveliness token, its ``.../infer`` queryable,
one frame at a time on its worker thread, the frame decoded and checked) with an ``infer`` that
sleeps ``--delay`` seconds and answers a valid empty Detections2D / Detections3D, which the real
fusion fuses (into no object). ``--workers`` of each kind, ``--workers-per-process`` of them in
one process (each its own session), each sleeping on up to ``--worker-threads`` frames at once,
so that the workers are never the bottleneck.

Why ``--worker-threads`` is 8 by default and not the real Worker's 1: a stand-in that takes several
frames at once (a GPU worker that batches) is never where frames queue, so the rounds measure the
fusion and mapper instances themselves. With ``--worker-threads 1`` the dispatch between several
fusion instances shows as well: each instance's :class:`fusemap.runtime.dispatch.Dispatcher` sees
only its own requests in flight and breaks ties at random, so two instances' frames sometimes
meet on one worker (docs/benchmarks.md has both runs).

Everything else is real, each its own process: a zenoh router (``fusemap.runtime.router``, a
free loopback port, multicast scouting off), the source service (scenes ``miniroom:1`` ..
``miniroom:5`` in turn, job k with seed k, rendered at ``--size``), the coordinator (``FUSEMAP_JOBS_MAX_ACTIVE`` = the jobs,
``FUSEMAP_JOB_WINDOW`` = ``--window``), and for each N of ``--instances`` N fusion and N mapper
instances (``python -m services.fusion.main`` etc. with ``FUSEMAP_INSTANCE``,
``FUSEMAP_ZENOH_CONNECT``, ``FUSEMAP_STATE_DIR`` = a fresh folder with ``{instance}``), started for
that round and stopped after it. A warm-up round (the largest N, not measured) renders the scenes
into the source's cache first. Each round creates ``--jobs`` jobs at once through the
coordinator's bus API (:class:`services.api.coordinator_client.CoordinatorClient`, the API's own
client) and waits for every one to end.

Prints, measured in one run on this machine: for each N, the round's wall time (the first job
created to the last job finished, from the coordinator's records), jobs/s and aggregate frames/s,
the CPU each group of processes used in it (cores: CPU seconds over the wall time, from
/proc/PID/stat) and the ratios N vs 1 (goals: 2 >= 1.8x, 4 >= 3.2x); and that each job was fused
and mapped by one instance only: its owners (the coordinator's record), and each instance's own
counters on its metrics queryable (fusion's ``frames_received_total``, the mapper's
``frames_integrated_total``) equal to ``--frames`` times the jobs it owns, summed over the
instances equal to every frame once. Exits 1 when a job did not complete or a frame was handled
by another instance than its job's owner; the goals are printed, not enforced (they depend on
the machine's free cores).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO))

from machine import describe  # noqa: E402
from tests.conftest import free_port  # noqa: E402
from fusemap.runtime.bus import BusConfig, open_session, payload_bytes, wait_for  # noqa: E402
from fusemap.runtime.stack import wait_router  # noqa: E402
from proto import keys  # noqa: E402

GOALS = {2: 1.8, 4: 3.2}                  # issue 31: N instances against one
MODE = "fused+propsel"                     # both branches: a frame waits for a 2D and a 3D stand-in
CLK_TCK = os.sysconf("SC_CLK_TCK")


# -- the detector stand-ins (processes of their own) -------------------------------------------------
def serve(router: str, kind: str, names: list[str], delay: float, threads: int = 1) -> None:
    """Stand-in workers of ``kind`` in this process, each the real Worker base with its own
    session, whose ``infer`` sleeps ``delay`` seconds (off the CPU, as a GPU worker waits for its
    device) and answers a valid empty reply the real fusion fuses; ``threads`` frames at once
    (1: the real Worker's one at a time)."""
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from fusemap.runtime.service import Worker
    from fusemap.runtime.settings import DetectorSettings, load
    from fusemap.runtime.wire import proposals_message
    from fusemap.types import Cuboids
    from proto import Detections2D

    class SleepingWorker(Worker):
        name = kind
        settings_class = DetectorSettings

        def infer(self, job: str, frame) -> tuple[bytes, float]:
            time.sleep(delay)
            if kind == "detector2d":
                height, width = np.asarray(frame.depth).shape[:2]
                return Detections2D(job, frame.seq, width, height, [], "stand-in", self.instance, delay).encode(), delay
            return proposals_message(job, frame.seq, Cuboids.empty(), "stand-in", self.instance, delay).encode(), delay

    workers = [SleepingWorker(load(DetectorSettings, instance=n), bus=BusConfig("client", [router])) for n in names]
    if threads > 1:                          # before any frame: nothing is sent to a stand-in before all are up
        for w in workers:
            single, w.runner = w.runner, ThreadPoolExecutor(threads, thread_name_prefix=f"infer-{kind}")
            single.shutdown(wait=False)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    print("ready", flush=True)
    try:
        while not stop:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        for w in workers:
            w.close()


# -- the processes ---------------------------------------------------------------------------------
def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a live process (utime + stime of /proc/PID/stat); 0 when gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK
    except (OSError, ValueError, IndexError):
        return 0.0


class Processes:
    """The router, the stand-ins and the services as child processes, each in a group of its own;
    every one is stopped at the end (SIGTERM, then SIGKILL)."""

    def __init__(self, router: str, root: Path):
        self.router, self.root = router, root
        self.env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                    "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"), "FUSEMAP_LOG_LEVEL": "WARNING",
                    "FUSEMAP_ZENOH_CONNECT": router}
        self.procs: dict[str, subprocess.Popen] = {}
        self.group: dict[str, str] = {}                     # name -> what it is (router, fusion, ...)
        self.started: dict[str, int] = {}                   # every process started: name -> pid
        self.logs = root / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)

    def spawn(self, name: str, group: str, argv: list[str], env: dict | None = None,
              stdout=subprocess.DEVNULL) -> subprocess.Popen:
        err = open(self.logs / f"{name}.log", "wb")
        try:
            p = subprocess.Popen(argv, env={**self.env, **(env or {})}, cwd=REPO, stdin=subprocess.DEVNULL,
                                 stdout=stdout, stderr=err, start_new_session=True, text=stdout is not None)
        finally:
            err.close()
        self.procs[name], self.group[name], self.started[name] = p, group, p.pid
        return p

    def start_router(self) -> None:
        p = self.spawn("router", "router", [sys.executable, "-m", "fusemap.runtime.router", self.router])
        wait_router(self.router, p, 30.0, self.logs / "router.log")

    def start_workers(self, name: str, kind: str, workers: list[str], delay: float, threads: int) -> None:
        p = self.spawn(name, "workers", [sys.executable, str(Path(__file__).resolve()), "--serve", kind,
                                         ",".join(workers), str(delay), str(threads), "--router", self.router],
                       stdout=subprocess.PIPE)
        line = p.stdout.readline()
        if line.strip() != "ready":
            raise RuntimeError(f"stand-ins {name} did not start (exit code {p.poll()}; see {self.logs / name}.log)")

    def start_service(self, name: str, service: str, env: dict) -> None:
        self.spawn(name, service, [sys.executable, "-m", f"services.{service}.main"],
                   env={"FUSEMAP_INSTANCE": name, **env})

    def cpu(self) -> dict[str, float]:
        return {n: cpu_seconds(p.pid) for n, p in self.procs.items() if p.poll() is None}

    def stop(self, name: str) -> None:
        p = self.procs.pop(name)
        self.group.pop(name, None)
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
            except ProcessLookupError:
                pass
        if p.stdout:
            p.stdout.close()

    def stop_all(self) -> None:
        for name in [n for n in self.procs if n != "router"] + (["router"] if "router" in self.procs else []):
            try:
                self.stop(name)
            except Exception as e:           # go on stopping the others
                print(f"could not stop {name}: {e}", file=sys.stderr)


# -- one round -------------------------------------------------------------------------------------
def alive(session, key: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(key, timeout=2))


def counter(session, service: str, instance: str, name: str) -> float:
    """One counter of an instance, summed over its labels, from its metrics queryable."""
    from prometheus_client.parser import text_string_to_metric_families

    for reply in session.get(keys.metrics(service, instance), timeout=5):
        if reply.ok is None:
            continue
        total = 0.0
        for family in text_string_to_metric_families(payload_bytes(reply.ok).decode()):
            total += sum(s.value for s in family.samples if s.name == f"fusemap_{name}")
        return total
    raise RuntimeError(f"{service} {instance} did not answer its metrics")


def worker_names(kind: str, workers: int) -> list[str]:
    return [f"{kind}-{i + 1:02d}" for i in range(workers)]


def inferred(session, workers: int) -> dict[str, dict[str, float]]:
    """Frames each stand-in answered so far (its ``frames_inferred_total``), by kind."""
    return {kind: {w: counter(session, kind, w, "frames_inferred_total") for w in worker_names(kind, workers)}
            for kind in keys.WORKER_KINDS}


def run_round(procs: Processes, session, client, args, n: int, label: str) -> dict:
    """Start ``n`` fusion and ``n`` mapper instances, run ``--jobs`` jobs through them, stop them:
    the round's numbers."""
    fusions = [f"fusion-{label}-{i + 1}" for i in range(n)]
    mappers = [f"mapper-{label}-{i + 1}" for i in range(n)]
    state = procs.root / "state" / label / "{instance}"
    for name in fusions:
        procs.start_service(name, "fusion", {"FUSEMAP_FUSION_THREADS": str(args.threads),
                                             "FUSEMAP_WORKER_INFLIGHT": "2", "FUSEMAP_BRANCH_DEADLINE": "30"})
    for name in mappers:
        procs.start_service(name, "mapper", {"FUSEMAP_STATE_DIR": str(state), "FUSEMAP_MAPPER_GRACE": "10"})
    try:
        for service, names in (("fusion", fusions), ("mapper", mappers)):
            for name in names:
                if not wait_for(lambda: alive(session, keys.alive(service, name)), 60, 0.2):
                    raise RuntimeError(f"{name} did not come up (see {procs.logs / name}.log)")
        time.sleep(1.0)                          # the coordinator's liveliness view catches up
        inferred0 = inferred(session, args.workers)
        cpu0 = procs.cpu()
        w0 = time.monotonic()
        jobs = []
        for k in range(args.jobs):               # one after another: each create returns once its owners hold it
            job, _ = client.create(f"{args.scene}:{k % 5 + 1}", MODE, {"size": args.size, "frames": args.frames,
                                                                     "time": "day", "seed": k})
            jobs.append(job.id)
        records = {}
        end = time.monotonic() + args.job_timeout
        while time.monotonic() < end:
            records = {j: client.get(j) for j in jobs}
            if all(r.ended for r in records.values()):
                break
            time.sleep(0.1)
        wall_polled = time.monotonic() - w0
        cpu1, group_of = procs.cpu(), dict(procs.group)
        check = {"fusion": {i: counter(session, "fusion", i, "frames_received_total") for i in fusions},
                 "mapper": {i: counter(session, "mapper", i, "frames_integrated_total") for i in mappers}}
        inferred1 = inferred(session, args.workers)
    finally:
        for name in fusions + mappers:
            procs.stop(name)
    not_done = [j for j, r in records.items() if r.state.value != "completed"]
    created = min(r.created for r in records.values())
    finished = max((r.finished or time.time()) for r in records.values())
    wall = finished - created
    owners = {j: dict(r.owners) for j, r in records.items()}
    # each instance handled its own jobs' frames, every one once
    mismatches = []
    for role, counts in check.items():
        for instance, got in counts.items():
            want = args.frames * sum(o.get(role) == instance for o in owners.values())
            if got != want:
                mismatches.append(f"{role} {instance}: {got:g} frames, its jobs have {want}")
        if sum(counts.values()) != args.frames * len(jobs):
            mismatches.append(f"{role}: {sum(counts.values()):g} frames over the instances, the jobs have "
                              f"{args.frames * len(jobs)}")
    groups: dict[str, float] = {}
    for name, t1 in cpu1.items():
        g = group_of.get(name, "?")
        groups[g] = groups.get(g, 0.0) + t1 - cpu0.get(name, 0.0)
    frames = args.frames * len(jobs)
    answered = {kind: {w: n1 - inferred0[kind][w] for w, n1 in per.items()} for kind, per in inferred1.items()}
    return {"workers_answered": answered,
            "workers_used": {kind: sum(1 for v in per.values() if v) for kind, per in answered.items()},
            "instances": n, "label": label, "wall_s": round(wall, 3), "wall_polled_s": round(wall_polled, 3),
            "jobs_per_s": len(jobs) / wall, "frames_per_s": frames / wall, "frames": frames,
            "states": {j: r.state.value for j, r in records.items()}, "not_completed": not_done,
            "owners": owners, "counters": check, "mismatches": mismatches,
            "jobs_per_instance": {role: {i: sum(o.get(role) == i for o in owners.values()) for i in names}
                                  for role, names in (("fusion", fusions), ("mapper", mappers))},
            "cpu_cores": {g: round(s / wall_polled, 2) for g, s in sorted(groups.items())},
            "cpu_cores_total": round(sum(groups.values()) / wall_polled, 2)}


def print_round(r: dict, base: dict | None) -> None:
    ratio = f"{r['frames_per_s'] / base['frames_per_s']:.2f}x" if base else "1.00x"
    per = " / ".join(str(v) for v in r["jobs_per_instance"]["fusion"].values())
    cpu = ", ".join(f"{g} {c:.2f}" for g, c in r["cpu_cores"].items())
    used = " / ".join(f"{r['workers_used'][k]} ({max(r['workers_answered'][k].values()):g})" for k in keys.WORKER_KINDS)
    print(f"| {r['instances']} | {r['wall_s']:.1f} | {r['jobs_per_s']:.2f} | {r['frames_per_s']:.1f} | {ratio} | "
          f"{per} | {used} | {r['cpu_cores_total']:.2f} ({cpu}) |", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--instances", type=int, nargs="+", default=[1, 2, 4], help="fusion and mapper instances per round")
    ap.add_argument("--jobs", type=int, default=8, help="jobs per round, all at once")
    ap.add_argument("--frames", type=int, default=48, help="frames per job")
    ap.add_argument("--size", default="64x48", help="frame size WxH")
    ap.add_argument("--scene", default="miniroom", help="scenes SCENE:1 .. SCENE:5, one per job in turn (job k with seed k)")
    ap.add_argument("--delay", type=float, default=0.1, help="seconds per frame of each detector stand-in")
    ap.add_argument("--threads", type=int, default=2, help="frames one fusion instance fuses at once "
                                                            "(FUSEMAP_FUSION_THREADS)")
    ap.add_argument("--window", type=int, default=4, help="frames a job has sent and not yet seen fused "
                                                          "(FUSEMAP_JOB_WINDOW)")
    ap.add_argument("--workers", type=int, default=8, help="detector stand-ins of each kind")
    ap.add_argument("--workers-per-process", type=int, default=4, help="stand-ins in one process")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of each N, interleaved (1, 2, 4, 1, 2, 4, ...); "
                                                          "the best of each N is compared")
    ap.add_argument("--job-timeout", type=float, default=300.0, help="seconds a round's jobs may take")
    ap.add_argument("--no-warmup", action="store_true", help="no warm-up round (the scenes are rendered in the first)")
    ap.add_argument("--dir", help="working folder (default: a temporary one, removed after)")
    ap.add_argument("--json", help="write every number to this file")
    ap.add_argument("--worker-threads", type=int, default=8,
                    help="frames one stand-in sleeps on at once (1: one at a time, as the real Worker base; "
                         "see the module's doc for why more)")
    ap.add_argument("--serve", nargs=4, metavar=("KIND", "NAMES", "DELAY", "THREADS"), help=argparse.SUPPRESS)
    ap.add_argument("--router", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve:
        serve(args.router, args.serve[0], args.serve[1].split(","), float(args.serve[2]), int(args.serve[3]))
        return 0
    if min(args.instances) < 1 or args.jobs < 1 or args.frames < 1 or args.workers < 1 or args.repeat < 1:
        ap.error("--instances, --jobs, --frames, --workers and --repeat take >= 1")

    def stopped(signum, _frame):             # SIGTERM: stop like Ctrl-C, through the finally below
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, stopped)
    try:
        if args.dir:
            return bench(args, Path(args.dir).resolve())
        with tempfile.TemporaryDirectory(prefix="bench-partition-") as tmp:
            return bench(args, Path(tmp))
    finally:
        signal.signal(signal.SIGTERM, previous)


def bench(args, root: Path) -> int:
    from services.api.coordinator_client import CoordinatorClient

    print(f"machine: {describe()}")
    ideal = args.threads / args.delay
    print(f"{args.jobs} jobs of {args.frames} frames ({args.scene}:1..5, seeds 0..{args.jobs - 1}, at {args.size}, mode {MODE}, window "
          f"{args.window}) per round; detector stand-ins of {args.delay * 1000:g} ms, {args.workers} of each kind; "
          f"{args.worker_threads} frame(s) at once each; fusion fuses {args.threads} frames at once (one instance's bound: {ideal:g} frames/s)", flush=True)
    procs = Processes(f"tcp/127.0.0.1:{free_port()}", root)
    session = None
    rounds: list[dict] = []
    ok = True
    try:
        procs.start_router()
        session = open_session(BusConfig("client", [procs.router]))
        for kind in keys.WORKER_KINDS:
            names = worker_names(kind, args.workers)
            for p in range(0, len(names), args.workers_per_process):
                procs.start_workers(f"{kind}-p{p // args.workers_per_process + 1}", kind,
                                    names[p:p + args.workers_per_process], args.delay, args.worker_threads)
        (root / "data").mkdir(exist_ok=True)
        procs.start_service("source", "source", {"FUSEMAP_DATA_ROOT": str(root / "data")})
        procs.start_service("coordinator", "coordinator", {
            "FUSEMAP_JOBS_STATE_DIR": str(root / "coordinator"), "FUSEMAP_JOBS_MAX_ACTIVE": str(args.jobs),
            "FUSEMAP_JOB_WINDOW": str(args.window), "FUSEMAP_JOB_STALL_TIMEOUT": "60"})
        for service, name in (("source", "source"), ("coordinator", "coordinator")):
            if not wait_for(lambda: alive(session, keys.alive(service, name)), 60, 0.2):
                raise RuntimeError(f"{name} did not come up (see {procs.logs / name}.log)")
        for kind in keys.WORKER_KINDS:
            if not wait_for(lambda: len([r for r in session.liveliness().get(keys.workers(kind), timeout=2)
                                         if r.ok is not None]) == args.workers, 30, 0.2):
                raise RuntimeError(f"not every {kind} stand-in is up")
        client = CoordinatorClient(session, timeout=60)
        if not args.no_warmup:
            t = time.monotonic()
            warm = run_round(procs, session, client, args, max(args.instances), "warmup")
            print(f"warm-up ({max(args.instances)} instances, scenes rendered into the cache): {time.monotonic() - t:.0f} s, "
                  f"{warm['frames_per_s']:.1f} frames/s (not counted)", flush=True)
        print("\n| fusion + mapper instances | wall s | jobs/s | frames/s | vs 1 | jobs per fusion instance | "
              "2D / 3D stand-ins that answered (most frames one answered) | CPU cores used (by process group) |")
        print("|---|---|---|---|---|---|---|---|")
        base = None
        for rep in range(args.repeat):
            for n in args.instances:
                r = run_round(procs, session, client, args, n, f"n{n}-r{rep + 1}")
                rounds.append(r)
                if n == min(args.instances) and n == 1 and base is None:
                    base = r
                print_round(r, base)
                for line in r["mismatches"]:
                    print(f"  NOT ONE OWNER: {line}")
                if r["not_completed"]:
                    print(f"  jobs not completed: {r['not_completed']} ({r['states']})")
                ok = ok and not r["mismatches"] and not r["not_completed"]
        best = {n: max((r for r in rounds if r["instances"] == n), key=lambda r: r["frames_per_s"])
                for n in args.instances}
        summary = {}
        if 1 in best:
            print()
            for n, goal in [(n, GOALS.get(n)) for n in args.instances if n != 1]:
                ratio = best[n]["frames_per_s"] / best[1]["frames_per_s"]
                summary[n] = ratio
                verdict = "" if goal is None else f" ({'meets' if ratio >= goal else 'MISSES'} the goal of >= {goal:g}x)"
                print(f"{n} vs 1 instance: {ratio:.2f}x{verdict}"
                      f"{' (best of ' + str(args.repeat) + ')' if args.repeat > 1 else ''}")
        owned_once = all(not r["mismatches"] for r in rounds)
        print(f"each job fused and mapped by one instance only (the instances' frames_received_total and "
              f"frames_integrated_total = frames x the jobs each owns): {'yes' if owned_once else 'NO'}")
    finally:
        if session is not None:
            session.close()
        procs.stop_all()
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": describe(), "args": vars(args), "rounds": rounds,
                                               "ratios": summary, "owned_once": owned_once,
                                               "processes": procs.started}, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

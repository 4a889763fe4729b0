"""Soak: many jobs through the stack ``fusemap up`` starts while its processes are SIGKILLed at random.

    python bench/bench_soak.py [--jobs 12] [--frames 20] [--size 160x120] [--concurrent 2]
        [--scenes office:5 miniroom:5 house:5 apartment:5] [--mode fused+propsel]
        [--targets detector2d detector3d mapper fusion router] [--kill-every 8 15] [--min-kills 0]
        [--seed 0] [--dir D] [--env FUSEMAP_X=V ...] [--json FILE] [--plot FILE.png]

The stack is the real one: ``fusemap up`` (a subprocess) on free loopback ports under ``--dir``
(a temporary folder unless given), whose supervisor restarts what dies per the compose restart
policies. The soak runs ``--jobs`` synthetic jobs (the scenes in turn, a seed each from
``--seed``; more while fewer than ``--min-kills`` kills have happened), ``--concurrent`` at a
time (a 429 from the API's cap of active jobs is waited out and tried again), while a killer thread SIGKILLs one live process of a service among ``--targets``
(pids from the stack's ``stack.json``) every ``--kill-every LO HI`` seconds (uniform, seeded by
``--seed``), and a sampler records every ``--sample-every`` seconds each process's resident memory
(VmRSS from /proc) and the state size (bytes of every file under the mapper's and the API's state
volumes: ``maps.sqlite3``, ``jobs.sqlite3`` and their WAL files).

At the end it prints the machine, the jobs by final state, frames sent and integrated, frames
lost SILENTLY (a job that ended ``completed`` with fewer frames in its map than the source has,
or any job whose reported ``missing + failed`` does not account for what its map lacks: the goal
is 0), the failures reported (degraded and failed jobs with their error text), the kills by
service and the restarts per process (from ``stack.json``), and RSS and state size at the
start, at the end and at their most. ``--json`` writes all of it; ``--plot`` draws RSS per process
and the state size over time with the kills marked. Exits 1 when a frame was lost silently or a
job did not end within ``--job-timeout``; 0 otherwise (failures that were reported are not
losses).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from machine import describe, rss_mb  # noqa: E402
from tests.conftest import free_port  # noqa: E402
from fusemap.client import ApiError, ApiUnreachable, Client, ClientError, TooManyJobs, Unavailable  # noqa: E402
from fusemap.runtime.process_table import read_state  # noqa: E402

ENDED = ("completed", "degraded", "failed", "cancelled")
TARGETS = ("detector2d", "detector3d", "mapper", "fusion", "router")
STATE_VOLUMES = {"mapper": "mapper-state", "coordinator": "coordinator-state"}     # what holds state, by service


def fusemap(*argv: str, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    """The real ``fusemap`` command line, as a subprocess."""
    return subprocess.run([sys.executable, "-m", "fusemap", *argv], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})


def state_bytes(root: Path) -> dict[str, int]:
    """Bytes of every file under each state volume of the stack (mapper, api), WAL files included."""
    out = {}
    for service, volume in STATE_VOLUMES.items():
        total = 0
        for f in (root / "volumes" / volume).rglob("*"):
            try:
                total += f.stat().st_size if f.is_file() else 0
            except OSError:                 # a WAL file checkpointed away meanwhile
                pass
        out[service] = total
    return out


def state_files(root: Path) -> dict[str, int]:
    """Bytes of each file under the state volumes, by its path under ``volumes/``."""
    out = {}
    for volume in STATE_VOLUMES.values():
        for f in sorted((root / "volumes" / volume).rglob("*")):
            if f.is_file():
                out[str(f.relative_to(root / "volumes"))] = f.stat().st_size
    return out


def processes(root: Path) -> dict[str, dict]:
    """The stack's processes as its supervisor records them, and the supervisor itself."""
    state = read_state(root) or {}
    procs = dict(state.get("processes") or {})
    sup = state.get("supervisor") or {}
    if sup.get("pid"):
        procs["supervisor"] = {"service": "supervisor", "pid": sup["pid"], "alive": True, "restarts": 0}
    return procs


@dataclass
class Kill:
    """One SIGKILL: when (seconds since the soak started), which process, its pid."""
    t: float
    process: str
    service: str
    pid: int


class Killer(threading.Thread):
    """SIGKILLs one live process (and its process group) of a service among ``targets`` every
    ``lo``-``hi`` seconds (uniform, from ``rng``) until :meth:`stop`."""

    def __init__(self, root: Path, targets, every: tuple[float, float], rng: random.Random, t0: float):
        super().__init__(name="soak-killer", daemon=True)
        self.root, self.targets, self.every, self.rng, self.t0 = root, set(targets), every, rng, t0
        self.kills: list[Kill] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.wait(self.rng.uniform(*self.every)):
            live = sorted(n for n, p in processes(self.root).items()
                          if p.get("service") in self.targets and p.get("alive"))
            if not live:
                continue
            name = self.rng.choice(live)
            p = processes(self.root)[name]
            try:
                os.killpg(p["pid"], signal.SIGKILL)
            except ProcessLookupError:      # it died on its own just now
                continue
            self.kills.append(Kill(round(time.monotonic() - self.t0, 2), name, p["service"], p["pid"]))
            print(f"  [{self.kills[-1].t:6.1f} s] killed {name} (pid {p['pid']})", flush=True)

    def stop(self) -> None:
        self._halt.set()


class Sampler(threading.Thread):
    """Every ``every`` seconds: each process's RSS (MB) and the state volumes' bytes."""

    def __init__(self, root: Path, every: float, t0: float):
        super().__init__(name="soak-sampler", daemon=True)
        self.root, self.every, self.t0 = root, every, t0
        self.samples: list[dict] = []
        self._halt = threading.Event()

    def sample(self) -> None:
        rss = {n: rss_mb(p["pid"]) for n, p in processes(self.root).items()}
        self.samples.append({"t": round(time.monotonic() - self.t0, 2),
                             "rss_mb": {n: None if math.isnan(v) else round(v, 1) for n, v in rss.items()},
                             "state_bytes": state_bytes(self.root)})

    def run(self) -> None:
        self.sample()
        while not self._halt.wait(self.every):
            self.sample()

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=10)
        self.sample()


@dataclass
class JobResult:
    """One soak job: what was asked, how it ended, and what its map holds."""
    n: int
    source: str
    seed: int
    id: str | None = None
    state: str = "not started"
    error: str | None = None
    frames: dict = field(default_factory=dict)     # the job's frame counts as GET /jobs/{id} gives them
    map_frames: int | None = None                  # frames in its map (None: no map)
    map_complete: bool | None = None
    seconds: float = 0.0
    retried_429: int = 0

    @property
    def expected(self) -> int:
        """Frames the map should hold: every frame of the source."""
        return max(self.frames.get("total") or 0, self.frames.get("sent") or 0)

    @property
    def lacks(self) -> int:
        """Frames of the source its map does not hold."""
        return max(0, self.expected - (self.map_frames or 0))

    @property
    def explained(self) -> int:
        """Frames the job itself says its map lacks (missing, failed in fusion)."""
        return (self.frames.get("missing") or 0) + (self.frames.get("failed") or 0)

    @property
    def lost_silently(self) -> int:
        """Frames lost without a word: all a ``completed`` map lacks; what a ``degraded`` job's
        missing + failed do not account for; for a failed or cancelled job with no error text,
        all its map lacks (with one, the job's failure is reported)."""
        if self.state == "completed":
            return self.lacks
        if self.state == "degraded":
            return max(0, self.lacks - self.explained)
        if self.state in ("failed", "cancelled"):
            return 0 if self.error else self.lacks
        return 0                            # not ended: counted apart

    @property
    def ended(self) -> bool:
        return self.state in ENDED


class Jobs:
    """Runs the soak's jobs ``concurrent`` at a time against the API at ``url``: ``jobs`` of them,
    the scenes in turn, each with a seed from ``seed``; more after those while ``more()`` says so."""

    def __init__(self, url: str, body: dict, scenes: list[str], jobs: int, seed: int, concurrent: int,
                 timeout: float, more=lambda: False):
        self.url, self.body, self.scenes, self.jobs, self.timeout = url, body, scenes, jobs, timeout
        self.concurrent, self.more = concurrent, more
        self.specs: list[JobResult] = []
        self._rng = random.Random(seed)
        self._lock = threading.Lock()

    def run(self) -> None:
        threads = [threading.Thread(target=self._worker, name=f"soak-jobs-{i}", daemon=True)
                   for i in range(self.concurrent)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()

    def _take(self) -> JobResult | None:
        """The next job to run, or None when the soak has run its jobs."""
        with self._lock:
            n = len(self.specs)
            if n >= self.jobs and not self.more():
                return None
            self.specs.append(JobResult(n, self.scenes[n % len(self.scenes)], self._rng.randrange(1000)))
            return self.specs[-1]

    def _worker(self) -> None:
        with Client(self.url, timeout=30) as api:
            while (job := self._take()) is not None:
                start = time.monotonic()
                try:
                    self._one(api, job)
                except Exception as e:      # the soak goes on; the job says what happened to it
                    job.state, job.error = "soak error", f"{type(e).__name__}: {e}"
                job.seconds = round(time.monotonic() - start, 1)
                f = job.frames
                print(f"job {job.n + 1}/{max(self.jobs, len(self.specs))} {job.source} seed {job.seed} ({job.id}): {job.state}, "
                      f"sent {f.get('sent')}, integrated {job.map_frames}, missing {f.get('missing')}, "
                      f"failed {f.get('failed')}, re-sent {f.get('resent')} in {job.seconds:.0f} s"
                      + (f" — {job.error}" if job.error else ""), flush=True)

    def _retrying(self, call, *args):
        """``call(*args)``, tried again for up to 60 s while the API does not answer."""
        end = time.monotonic() + 60
        while True:
            try:
                return call(*args)
            except ApiUnreachable:
                if time.monotonic() > end:
                    raise
                time.sleep(1.0)

    def _one(self, api: Client, job: JobResult) -> None:
        body = {**self.body, "source": job.source, "options": {**self.body["options"], "seed": job.seed}}
        while True:
            try:
                job.id = self._retrying(api.create_job, body["source"], body.get("mode"), body["options"]).id
                break
            except TooManyJobs as e:
                job.retried_429 += 1
                time.sleep(min(e.retry_after or 1.0, 5.0))
            except ApiError as e:
                job.state, job.error = "refused", f"POST /jobs answered {e.status}: {e.error[:300]}"
                return
        end = time.monotonic() + self.timeout
        while time.monotonic() < end:
            s = self._retrying(api.get_job, job.id)
            job.state, job.error, job.frames = s.state.value, s.error, s.frames.model_dump()
            if job.ended:
                break
            time.sleep(0.5)
        else:
            job.state = f"not ended after {self.timeout:.0f} s ({job.state})"
            return
        self._map(api, job)

    def _map(self, api: Client, job: JobResult) -> None:
        """The job's map: its frames and completeness (a 503 while the mapper is down or busy is
        asked again for up to 60 s; no map at all counts as 0 frames)."""
        end = time.monotonic() + 60
        while True:
            try:
                m = self._retrying(api.get_map, job.id)
                job.map_frames, job.map_complete = m.frames, m.complete
                return
            except Unavailable:
                if time.monotonic() > end:
                    job.map_frames = None
                    return
            except ApiError:
                job.map_frames = None
                return
            time.sleep(1.0)


def start_stack(root: Path, env: dict[str, str]) -> tuple[str, str]:
    """``fusemap up`` under ``root`` on free ports: (the router endpoint, the API's URL)."""
    router, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    up = fusemap("up", "--dir", str(root), "--router", router, "--api-port", str(port), "--timeout", "240",
                 timeout=300, env=env)
    if up.returncode != 0:
        raise RuntimeError(f"fusemap up failed ({up.returncode}): {up.stdout}{up.stderr}")
    return router, f"http://127.0.0.1:{port}"


def healthy(url: str) -> bool:
    """Whether the API's ``/health`` says ok (every core service and a worker of each kind present)."""
    try:
        with Client(url, timeout=5) as api:
            return api.health().status == "ok"
    except ClientError:
        return False


def wait_restarted(root: Path, url: str, kills: list[Kill], timeout: float = 90.0) -> bool:
    """Wait until every killed process is alive again and ``/health`` says ok; whether they are."""
    names = {k.process for k in kills}
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        procs = processes(root)
        if all(procs.get(n, {}).get("alive") for n in names) and healthy(url):
            return True
        time.sleep(0.5)
    return False


def series(samples: list[dict], what: str) -> dict[str, list]:
    """One value list per process (``rss_mb``) or volume (``state_bytes``), aligned with the samples."""
    names = sorted({n for s in samples for n in s[what]})
    return {n: [s[what].get(n) for s in samples] for n in names}


def start_end_max(values: list) -> dict:
    vals = [v for v in values if v is not None]
    return {"start": vals[0], "end": vals[-1], "max": max(vals)} if vals else {"start": None, "end": None, "max": None}


def summarize(results: list[JobResult], kills: list[Kill], procs: dict, samples: list[dict], restarted: bool) -> dict:
    """Every number the soak reports, as one JSON-able dict."""
    by_state: dict[str, int] = {}
    for r in results:
        by_state[r.state] = by_state.get(r.state, 0) + 1
    kills_by: dict[str, int] = {}
    for k in kills:
        kills_by[k.service] = kills_by.get(k.service, 0) + 1
    killed_procs: dict[str, int] = {}
    for k in kills:
        killed_procs[k.process] = killed_procs.get(k.process, 0) + 1
    frame_sum = {key: sum(r.frames.get(key) or 0 for r in results) for key in
                 ("total", "sent", "fused", "failed", "missing", "resent")}
    return {
        "jobs": len(results), "by_state": by_state,
        "not_ended": [r.n for r in results if not r.ended],
        "frames": {**frame_sum, "in_maps": sum(r.map_frames or 0 for r in results)},
        "lost_silently": sum(r.lost_silently for r in results),
        "lost_silently_jobs": [asdict(r) for r in results if r.lost_silently],
        "failures_reported": [{"job": r.id, "source": r.source, "seed": r.seed, "state": r.state, "error": r.error,
                               "map_frames": r.map_frames, "frames": r.frames}
                              for r in results if r.state in ("degraded", "failed", "cancelled")],
        "kills": len(kills), "kills_by_service": kills_by, "kills_by_process": killed_procs,
        "restarts": {n: p.get("restarts") for n, p in procs.items() if n != "supervisor"},
        "unexplained_restarts": {n: p.get("restarts", 0) - killed_procs.get(n, 0) for n, p in procs.items()
                                 if n != "supervisor" and p.get("restarts", 0) != killed_procs.get(n, 0)},
        "all_restarted": restarted,
        "rss_mb": {n: start_end_max(v) for n, v in series(samples, "rss_mb").items()},
        "state_bytes": {n: start_end_max(v) for n, v in series(samples, "state_bytes").items()},
    }


def print_report(s: dict, args, wall: float) -> None:
    f = s["frames"]
    print()
    print(f"machine: {describe()}")
    print(f"soak: {s['jobs']} jobs of {args.frames} frames at {args.size}, mode {args.mode}, scenes "
          f"{' '.join(args.scenes)}, {args.concurrent} at a time; SIGKILL every {args.kill_every[0]:g}-"
          f"{args.kill_every[1]:g} s among {' '.join(args.targets)} (seed {args.seed}); {wall:.0f} s")
    print("jobs: " + ", ".join(f"{k} {v}" for k, v in sorted(s["by_state"].items())))
    print(f"frames: sent {f['sent']} of {f['total']}, in the maps {f['in_maps']}, fused {f['fused']}, "
          f"failed in fusion {f['failed']}, missing (named) {f['missing']}, re-sent {f['resent']}")
    print(f"frames lost SILENTLY: {s['lost_silently']} (goal 0)")
    for j in s["lost_silently_jobs"]:
        print(f"  job {j['id']} {j['source']} seed {j['seed']}: {j['state']}, map {j['map_frames']}, frames {j['frames']}")
    if s["not_ended"]:
        print(f"jobs that did not end: {len(s['not_ended'])}")
    print(f"failures reported: {len(s['failures_reported'])}")
    for j in s["failures_reported"]:
        print(f"  job {j['job']} {j['source']} seed {j['seed']}: {j['state']} (map {j['map_frames']} frames): {j['error']}")
    print(f"kills: {s['kills']} (" + ", ".join(f"{k} {v}" for k, v in sorted(s["kills_by_service"].items())) + ")")
    print("restarts (stack.json): " + ", ".join(f"{k} {v}" for k, v in s["restarts"].items())
          + f"; every killed process alive again and /health ok: {'yes' if s['all_restarted'] else 'NO'}")
    if s["unexplained_restarts"]:
        print("restarts minus kills (a process that exited on its own, or a kill not restarted yet): "
              + ", ".join(f"{k} {v:+d}" for k, v in s["unexplained_restarts"].items()))
    print("RSS MB start / end / max: " + ", ".join(
        f"{n} {v['start']:.0f}/{v['end']:.0f}/{v['max']:.0f}" for n, v in s["rss_mb"].items() if v["max"] is not None))
    print("state KiB start / end / max: " + ", ".join(
        f"{n} {v['start'] / 1024:.0f}/{v['end'] / 1024:.0f}/{v['max'] / 1024:.0f}" for n, v in s["state_bytes"].items()))
    print("state files at the end (KiB): " + ", ".join(f"{n} {b / 1024:.0f}" for n, b in s.get("state_files", {}).items()))


def plot(path: str, samples: list[dict], kills: list[Kill]) -> None:
    """RSS per process and state size over time, with the kills marked (a small PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [s["t"] for s in samples]
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    for name, v in series(samples, "rss_mb").items():
        a.plot(t, [math.nan if x is None else x for x in v], lw=1, label=name)
    for name, v in series(samples, "state_bytes").items():
        b.plot(t, [x / 1024 for x in v], lw=1.2, label=f"{name} state")
    for ax in (a, b):
        for k in kills:
            ax.axvline(k.t, color="0.55", lw=0.7, ls="--")
    for k in kills:                         # which process each kill took, along the top
        a.annotate(k.process, (k.t, 1.0), xycoords=("data", "axes fraction"), xytext=(1, -2),
                   textcoords="offset points", rotation=90, va="top", fontsize=5.5, color="0.3")
    a.set_ylabel("RSS (MB)")
    a.legend(fontsize=6, ncol=3, loc="center left")
    b.set_ylabel("state (KiB)")
    b.set_xlabel("seconds")
    b.legend(fontsize=7, loc="upper left")
    a.set_title("soak: resident memory per process and state size; dashed: a SIGKILL", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=12)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--mode", default="fused+propsel")
    ap.add_argument("--scenes", nargs="+", default=["office:5", "miniroom:5", "house:5", "apartment:5"])
    ap.add_argument("--concurrent", type=int, default=2, help="jobs at a time")
    ap.add_argument("--targets", nargs="+", default=list(TARGETS), help="services whose processes are killed")
    ap.add_argument("--kill-every", type=float, nargs=2, default=[8.0, 15.0], metavar=("LO", "HI"),
                    help="seconds between kills, uniform in [LO, HI]")
    ap.add_argument("--min-kills", type=int, default=0, help="run more jobs after --jobs until at least this "
                                                                "many kills have happened")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sample-every", type=float, default=2.0, help="seconds between RSS / state samples")
    ap.add_argument("--job-timeout", type=float, default=600.0, help="seconds a job may take before it counts "
                                                                     "as not ended")
    ap.add_argument("--dir", help="the stack's folder (default: a temporary one, removed after)")
    ap.add_argument("--env", action="append", default=[], metavar="FUSEMAP_X=V",
                    help="a setting for every service of the stack")
    ap.add_argument("--json", help="write every number to this file")
    ap.add_argument("--plot", help="draw RSS and state size over time into this PNG")
    args = ap.parse_args(argv)
    if args.jobs < 1 or args.concurrent < 1 or not 0 < args.kill_every[0] <= args.kill_every[1]:
        ap.error("--jobs and --concurrent take >= 1, --kill-every LO HI takes 0 < LO <= HI")
    bad = [e for e in args.env if "=" not in e]
    if bad:
        ap.error(f"--env takes NAME=VALUE, got {bad}")
    return args


def soak(args: argparse.Namespace, root: Path) -> dict:
    """Run the soak on a stack under ``root``; the report (:func:`summarize`, plus the samples and kills)."""
    env = dict(e.split("=", 1) for e in args.env)
    env.setdefault("FUSEMAP_LOG_LEVEL", "WARNING")
    t_up = time.monotonic()
    router, url = start_stack(root, env)
    print(f"stack up in {time.monotonic() - t_up:.0f} s: {url} (router {router}, folder {root})", flush=True)
    try:
        t0 = time.monotonic()
        sampler = Sampler(root, args.sample_every, t0)
        killer = Killer(root, args.targets, tuple(args.kill_every), random.Random(args.seed), t0)
        body = {"mode": args.mode, "options": {"frames": args.frames, "size": args.size}}
        jobs = Jobs(url, body, args.scenes, args.jobs, args.seed, args.concurrent, args.job_timeout,
                    more=lambda: len(killer.kills) < args.min_kills)
        results = jobs.specs
        sampler.start()
        killer.start()
        try:
            jobs.run()
        finally:
            killer.stop()
            killer.join(timeout=10)
        restarted = wait_restarted(root, url, killer.kills)
        sampler.stop()
        wall = time.monotonic() - t0
        report = summarize(results, killer.kills, processes(root), sampler.samples, restarted)
        report["state_files"] = state_files(root)
    finally:
        down = fusemap("down", "--dir", str(root), timeout=120)
        if down.returncode != 0:
            print(f"fusemap down failed: {down.stdout}{down.stderr}", file=sys.stderr)
    report.update(machine=describe(), args=vars(args), wall_s=round(wall, 1), url=url, router=router,
                  jobs_detail=[asdict(r) for r in results], kill_times=[asdict(k) for k in killer.kills],
                  samples=sampler.samples)
    return report


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    print(f"machine: {describe()}", flush=True)
    if args.dir:
        report = soak(args, Path(args.dir).resolve())
    else:
        with tempfile.TemporaryDirectory(prefix="bench-soak-") as tmp:
            report = soak(args, Path(tmp))
    print_report(report, args, report["wall_s"])
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    if args.plot:
        plot(args.plot, report["samples"], [Kill(**k) for k in report["kill_times"]])
    return 1 if report["lost_silently"] or report["not_ended"] else 0


if __name__ == "__main__":
    sys.exit(main())

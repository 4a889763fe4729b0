"""Soak: many jobs through the stack ``fusemap up`` starts while its processes are SIGKILLed at random.

    python bench/bench_soak.py [--jobs 12] [--frames 20] [--size 160x120] [--concurrent 2]
        [--scenes office:5 miniroom:5 house:5 apartment:5] [--mode fused+propsel]
        [--targets detector2d detector3d mapper fusion router] [--kill-every 8 15] [--min-kills 0]
        [--liars 0] [--lie-every 0.2 0.5] [--seed 0] [--dir D] [--env FUSEMAP_X=V ...] [--json FILE]
        [--plot FILE.png] [--scale fusion=2 --scale mapper=2 ...]

The stack is the real one: ``fusemap up`` (a subprocess) on free loopback ports under ``--dir``
(a temporary folder unless given), whose supervisor restarts what dies per the compose restart
policies; ``--scale SERVICE=N`` (given to ``fusemap up --scale``) runs N instances of a service,
so with ``--scale fusion=2 --scale mapper=2`` the jobs are partitioned over two fusion and two
mapper instances (each job fused and mapped by the one of each the coordinator chose: issue 31)
and those instances are SIGKILLed among the others (a killed owner's jobs go on when it is
restarted, or are handed to the other instance once it has been gone
``FUSEMAP_JOBS_OWNER_LOST`` seconds). The soak runs ``--jobs`` synthetic jobs (the scenes in turn, a seed each from
``--seed``; more while fewer than ``--min-kills`` kills have happened), ``--concurrent`` at a
time (a 429 from the API's cap of active jobs is waited out and tried again, and so is a 503 while
the router is restarted and the API reaches no coordinator), while a killer thread SIGKILLs one
live process of a service among ``--targets`` (pids from the stack's ``stack.json``) every
``--kill-every LO HI`` seconds (uniform, seeded by ``--seed``; ``--targets`` with no service
kills nothing), and a sampler records every ``--sample-every`` seconds each process's resident
memory (VmRSS from /proc) and the state size (bytes of every file under the mapper's and the
API's state volumes: ``maps.sqlite3``, ``jobs.sqlite3`` and their WAL files).

``--liars N`` adds N lying peers (:class:`Liar`): each logs in to the stack's router with the
stack's real ``bridge``, ``api`` and ``source`` credentials and every ``--lie-every LO HI`` seconds
puts one lie (:data:`LIES`) for a job the API lists as running: forged end-of-stream controls (no
token, a wrong one, a count short of the frames sent, a count of 2**63) on the job's ``control``
key and on its ``lifecycle`` key (the coordinator's alone), forged ``cancel`` and ``delete`` on
both, a control naming another job, a frame and a fused message with ``seq = 2**63`` (msgpack by
hand), frames of jobs nobody knows (no fusion instance owns such a job, so none subscribes its
frames key: the router delivers them to no one and nothing changes; no FrameError comes back
and no service counts them), and frames of a running job that do not carry its token (its owner
fusion drops them; one put just as its job ended reaches no one, as the made-up jobs' do). The
docs/security.md section "A peer with credentials that lies" gives the rules no lie may break.

At the end it prints the machine, the jobs by final state, frames sent and integrated, frames
lost SILENTLY (a job that ended ``completed`` with fewer frames in its map than the source has,
or any job whose reported ``missing + failed`` does not account for what its map lacks: the goal
is 0), the failures reported (degraded and failed jobs with their error text), the kills by
service and the restarts per process (from ``stack.json``), and RSS and state size at the
start, at the end and at their most, and each job's owners (fusion and mapper instances); with
liars, the lies by kind and role (and how many the router let through), the frames of made-up
jobs (and how many a FrameError answered: goal 0), the services' refusal counters
from the API's ``/v1/metrics`` (``fusemap_controls_refused_total`` by reason,
``fusemap_bad_messages_total`` by key, ``fusemap_frame_errors_total``, each by service) and the
jobs a lie changed: any job ended ``cancelled`` (the soak cancels none) and, when nothing was
killed, any job not ``completed`` with every frame of its source in its map (goal 0). ``--json``
writes all of it; ``--plot`` draws RSS per process and the state size over time with the kills
marked. Exits 1 when a frame was lost silently, a job did not end within ``--job-timeout`` or a
lie changed a job; 0 otherwise (failures that were reported are not losses).
"""

from __future__ import annotations

import argparse
import dataclasses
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

import msgpack  # noqa: E402
import numpy as np  # noqa: E402
import zenoh  # noqa: E402
from prometheus_client.parser import text_string_to_metric_families  # noqa: E402

from machine import describe, rss_mb  # noqa: E402
from tests.conftest import free_port  # noqa: E402
from fusemap.client import ApiError, ApiUnreachable, Client, ClientError, TooManyJobs, Unavailable  # noqa: E402
from fusemap.runtime.access import ROLES  # noqa: E402
from fusemap.runtime.bus import open_session, publish  # noqa: E402
from fusemap.runtime.process_table import read_state  # noqa: E402
from fusemap.runtime.stack import stack_bus  # noqa: E402
from proto import Control, FrameMessage, FusedDetections, keys  # noqa: E402

ENDED = ("completed", "degraded", "failed", "cancelled")
TARGETS = ("detector2d", "detector3d", "mapper", "fusion", "router")
STATE_VOLUMES = {"mapper": "mapper-state", "coordinator": "coordinator-state"}     # what holds state, by service
# the roles whose real credentials a lying peer holds: a robot bridge's, and those of two services
# a compromised container would give away (docs/security.md, "A peer with credentials that lies")
LIAR_ROLES = ("bridge", "api", "source")
# what a liar puts, each kind for one running job unless it says otherwise (Liar.lie)
LIES = (
    "eos-no-token",         # control key: an end-of-stream without a token, counting every frame
    "eos-wrong-token",      # control key: an end-of-stream with a made-up token
    "eos-short",            # control key: an end-of-stream counting fewer frames than were sent
    "eos-count-2^63",       # control key: an end-of-stream with frames = 2**63 (past proto.MAX_SEQ)
    "eos-lifecycle",        # lifecycle key (the coordinator's alone): an end-of-stream counting fewer frames
    "cancel-control",       # control key: a cancel
    "delete-control",       # control key: a delete
    "cancel-lifecycle",     # lifecycle key: a cancel
    "delete-lifecycle",     # lifecycle key: a delete
    "control-other-job",    # control key of one job: an end-of-stream or a cancel naming another job
    "frame-seq-2^63",       # frames key: a frame with seq = 2**63
    "fused-seq-2^63",       # fused key: a fused message with seq = 2**63
    "frame-unknown-job",    # frames key of a job nobody knows (no running job needed): a valid frame
    "frame-wrong-token",    # frames key of a running job: a valid frame of one of its seqs, not carrying its token
)
LIST_EVERY = 0.5             # seconds a liar's list of the running jobs is used before it asks the API again
HUGE = 2**63                 # past proto.MAX_SEQ (2**53 - 1) and past int64: msgpack's uint64
CLASSES = 31                 # the width of the benchbot class list's probability vectors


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


def may_put(role: str, key: str) -> bool:
    """Whether the router lets ``role`` put on ``key`` (:data:`fusemap.runtime.access.ROLES`):
    what it does not, it drops, and no service sees."""
    return any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in ROLES[role].put)


def repacked(payload: bytes, **fields) -> bytes:
    """An encoded message with ``fields`` replaced, packed by hand with msgpack (the encoders
    write any int, so the decoder's bounds are what is tried)."""
    body = msgpack.unpackb(payload, raw=False)
    body.update(fields)
    return msgpack.packb(body, use_bin_type=True)


def tiny_frame(job: str, seq: int = 0) -> FrameMessage:
    """A valid 8x8 frame of ``job``: every field within the contract."""
    K = np.array([[5.0, 0, 4], [0, 5.0, 4], [0, 0, 1]])
    return FrameMessage(job, seq, 0.0, np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8), np.uint16), K, np.eye(4))


def tiny_fused(job: str, seq: int = 0) -> FusedDetections:
    """A valid fused message of ``job`` with no detection."""
    return FusedDetections(job, seq, 0.0, "3d", np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, CLASSES), np.float32),
                           np.zeros(0, np.float32), [])


class Liar(threading.Thread):
    """A peer that logs in to the stack's router with real credentials (one session of each of
    :data:`LIAR_ROLES`, the stack's own passwords: :func:`fusemap.runtime.stack.stack_bus`) and
    every ``lo``-``hi`` seconds puts one lie of :data:`LIES` for a job the API lists as running
    (asked at most every :data:`LIST_EVERY` seconds): the kinds in a shuffled round, each kind
    sent by the roles in turn (every role sends a third of each round), the job at random.
    Counts what it sent by kind and role, which of those the router lets through
    (:func:`may_put`; the rest it drops). No fusion instance owns a made-up job, so nobody
    subscribes its frames key and nothing answers its frame: a FrameError for one (the bridge's
    session subscribes to every job's errors) would mean someone heard it, and is counted, with
    the seconds it took (goal: none)."""

    def __init__(self, n: int, router: str, compose_file: str | None, url: str, every: tuple[float, float],
                 rng: random.Random):
        super().__init__(name=f"soak-liar-{n}", daemon=True)
        self.n, self.router, self.compose_file, self.url, self.every, self.rng = n, router, compose_file, url, every, rng
        self.sent: dict[str, dict[str, int]] = {kind: {} for kind in LIES}      # kind -> role -> lies
        self.reached: dict[str, int] = {kind: 0 for kind in LIES}               # kind -> lies the router let through
        self.put_errors: list[str] = []
        self.unknown_sent: dict[str, float] = {}       # made-up job -> when its frame was put (the router let it through)
        self.unknown_answered: dict[str, float] = {}   # made-up job -> seconds until a FrameError came (goal: none)
        self.unknown_error = ""                        # one FrameError's words, for the report
        self._lock = threading.Lock()
        self._halt = threading.Event()
        self._round: list[str] = []
        self.last_put = -math.inf                     # when the last lie was put (monotonic)
        self._listed: tuple[float, list] = (-math.inf, [])     # when the running jobs were listed, and they

    def run(self) -> None:
        sessions = {}
        try:
            for role in LIAR_ROLES:
                sessions[role] = open_session(stack_bus(self.router, role, self.compose_file))
            sub = sessions["bridge"].declare_subscriber(keys.ALL_JOB_ERRORS, self._on_error)
            with Client(self.url, timeout=10) as api:
                while not self._halt.wait(self.rng.uniform(*self.every)):
                    self.once(api, sessions)
            sub.undeclare()
        except Exception as e:               # the soak goes on; the report says the liar stopped
            self.put_errors.append(f"liar stopped: {type(e).__name__}: {e}")
        finally:
            for session in sessions.values():
                session.close()

    def once(self, api: Client, sessions: dict) -> None:
        """One lie: the next kind of the round, for a running job (none running: only a lie
        that needs no job is sent, else nothing)."""
        if time.monotonic() - self._listed[0] > LIST_EVERY:
            try:
                self._listed = (time.monotonic(), api.list_jobs("running").jobs)
            except ClientError:              # the API or the coordinator is down (a kill): no job known
                self._listed = (time.monotonic(), [])
        running = self._listed[1]
        if not self._round:
            self._round = self.rng.sample(LIES, len(LIES))
        kind = self._round[0]
        if not running and kind != "frame-unknown-job":
            return
        self._round.pop(0)
        role = LIAR_ROLES[(sum(self.sent[kind].values()) + LIES.index(kind)) % len(LIAR_ROLES)]
        key, payload, unknown = self.lie(kind, running)
        reaches = may_put(role, key)
        try:
            publish(sessions[role], key, payload)
        except Exception as e:               # the router is down (a kill): counted, not sent
            self.put_errors.append(f"{kind} as {role}: {type(e).__name__}: {e}")
            return
        with self._lock:
            self.last_put = time.monotonic()
            self.sent[kind][role] = self.sent[kind].get(role, 0) + 1
            self.reached[kind] += reaches
            if unknown and reaches:
                self.unknown_sent[unknown] = time.monotonic()

    def lie(self, kind: str, running: list) -> tuple[str, bytes, str | None]:
        """(key, payload, the made-up job id of a frame-unknown-job lie or None) of one lie of
        ``kind`` for one of the ``running`` jobs (JobSummary)."""
        if kind == "frame-unknown-job":
            job = f"liar{self.n}-{sum(self.sent[kind].values())}-{self.rng.randrange(10**6)}"
            return keys.frames(job), tiny_frame(job).encode(), job
        target = self.rng.choice(running)
        job, sent, total = target.id, target.frames.sent or 0, target.frames.total or 0
        wrong = "%064x" % self.rng.getrandbits(256)
        fewer = self.rng.randrange(0, sent) if sent else 0
        if kind == "eos-no-token":
            return keys.control(job), Control(job, "end-of-stream", frames=max(sent, total)).encode(), None
        if kind == "eos-wrong-token":
            return keys.control(job), Control(job, "end-of-stream", frames=max(sent, total), token=wrong).encode(), None
        if kind == "eos-short":
            return keys.control(job), Control(job, "end-of-stream", frames=fewer, token=wrong).encode(), None
        if kind == "eos-count-2^63":
            body = repacked(Control(job, "end-of-stream", frames=0, token=wrong).encode(), frames=HUGE)
            return keys.control(job), body, None
        if kind == "eos-lifecycle":
            return keys.lifecycle(job), Control(job, "end-of-stream", frames=fewer).encode(), None
        if kind in ("cancel-control", "delete-control", "cancel-lifecycle", "delete-lifecycle"):
            action, where = kind.split("-")
            key = keys.control(job) if where == "control" else keys.lifecycle(job)
            return key, Control(job, action).encode(), None
        if kind == "control-other-job":
            others = [j.id for j in running if j.id != job]
            other = self.rng.choice(others) if others else f"liar{self.n}-other"
            action = self.rng.choice(("end-of-stream", "cancel"))
            return keys.control(job), Control(other, action, frames=0 if action == "end-of-stream" else None,
                                              token=wrong).encode(), None
        if kind == "frame-seq-2^63":
            return keys.frames(job), repacked(tiny_frame(job).encode(), seq=HUGE), None
        if kind == "fused-seq-2^63":
            return keys.fused(job), repacked(tiny_fused(job).encode(), seq=HUGE), None
        if kind == "frame-wrong-token":
            seq = self.rng.randrange(max(total, 1))
            return keys.frames(job), dataclasses.replace(tiny_frame(job, seq), token=wrong).encode(), None
        raise ValueError(f"no such lie: {kind!r}")

    def _on_error(self, sample) -> None:
        try:
            job = keys.parse_job(str(sample.key_expr))
        except ValueError:
            return
        with self._lock:
            put = self.unknown_sent.get(job)
            if put is not None and job not in self.unknown_answered:
                self.unknown_answered[job] = round(time.monotonic() - put, 3)
                if not self.unknown_error:
                    try:
                        self.unknown_error = msgpack.unpackb(sample.payload.to_bytes(), raw=False).get("error", "")
                    except Exception:
                        pass

    def stop(self, answers: float = 2.0, settle: float = 1.0) -> None:
        """Stop lying; wait ``settle`` seconds after the last lie (for the services to count it:
        their counters are read next) and ``answers`` seconds after the last frame of a made-up
        job (a FrameError for it, were one to come, is counted), then close the sessions."""
        self._halt.set()
        self.join(timeout=15)
        while True:
            with self._lock:
                last_unknown = max(self.unknown_sent.values(), default=-math.inf)
                wait = max(self.last_put + settle, last_unknown + answers) - time.monotonic()
            if wait <= 0:
                break
            time.sleep(min(wait, 0.1))


def lies_report(liars: list[Liar], every: tuple[float, float]) -> dict:
    """What the liars sent, by kind and by role, what reached the services, the frame lies whose
    and the FrameErrors for frames of made-up jobs (none should come)."""
    by_kind = {kind: sum(sum(lr.sent[kind].values()) for lr in liars) for kind in LIES}
    by_role = {role: sum(lr.sent[kind].get(role, 0) for lr in liars for kind in LIES) for role in LIAR_ROLES}
    answers = [s for lr in liars for s in lr.unknown_answered.values()]
    return {
        "liars": len(liars), "every": list(every),
        "by_kind": by_kind if liars else {}, "by_role": by_role if liars else {},
        "by_kind_and_role": {kind: {role: sum(lr.sent[kind].get(role, 0) for lr in liars) for role in LIAR_ROLES}
                             for kind in LIES} if liars else {},
        "reached_services": {kind: sum(lr.reached[kind] for lr in liars) for kind in LIES} if liars else {},
        "put_errors": [e for lr in liars for e in lr.put_errors],
        "unknown_job_frames": {"sent": sum(len(lr.unknown_sent) for lr in liars), "answered": len(answers),
                               "max_answer_s": max(answers) if answers else None,
                               "median_answer_s": sorted(answers)[len(answers) // 2] if answers else None,
                               "example_error": next((lr.unknown_error for lr in liars if lr.unknown_error), "")},
    }


REFUSAL_COUNTERS = {                        # counter: the label that says what was refused
    "fusemap_controls_refused_total": "reason",
    "fusemap_bad_messages_total": "key",
    "fusemap_frame_errors_total": None,
    "fusemap_frames_refused_total": None,
}


def refusals(metrics_text: str) -> dict:
    """The services' refusal counters in the API's ``/v1/metrics`` text, summed over each
    service's instances: ``{counter: {service: {reason or key: n}}}`` (the counters of a process
    killed meanwhile start again from 0)."""
    out: dict[str, dict] = {name.removeprefix("fusemap_"): {} for name in REFUSAL_COUNTERS}
    for family in text_string_to_metric_families(metrics_text):
        for sample in family.samples:
            if sample.name not in REFUSAL_COUNTERS:
                continue
            label = REFUSAL_COUNTERS[sample.name]
            by_service = out[sample.name.removeprefix("fusemap_")].setdefault(sample.labels.get("service", "?"), {})
            what = sample.labels.get(label, "?") if label else "frames"
            by_service[what] = by_service.get(what, 0) + int(sample.value)
    return out


def api_metrics(url: str) -> str:
    """The API's ``/v1/metrics`` text ("" when it does not answer)."""
    try:
        with Client(url, timeout=30) as api:
            return api.metrics()
    except ClientError:
        return ""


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
    owners: dict = field(default_factory=dict)     # the fusion and mapper instances that owned it at the end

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

    def _retrying(self, call, *args, also: tuple = ()):
        """``call(*args)``, tried again for up to 60 s while the API does not answer (or answers
        one of ``also``)."""
        end = time.monotonic() + 60
        while True:
            try:
                return call(*args)
            except (ApiUnreachable, *also):
                if time.monotonic() > end:
                    raise
                time.sleep(1.0)

    def _one(self, api: Client, job: JobResult) -> None:
        body = {**self.body, "source": job.source, "options": {**self.body["options"], "seed": job.seed}}
        while True:
            try:
                # a 503: no coordinator answered the API (the router is being restarted)
                job.id = self._retrying(api.create_job, body["source"], body.get("mode"), body["options"],
                                        also=(Unavailable,)).id
                break
            except TooManyJobs as e:
                job.retried_429 += 1
                time.sleep(min(e.retry_after or 1.0, 5.0))
            except ApiError as e:
                job.state, job.error = "refused", f"POST /jobs answered {e.status}: {e.error[:300]}"
                return
        end = time.monotonic() + self.timeout
        while time.monotonic() < end:
            s = self._retrying(api.get_job, job.id, also=(Unavailable,))
            job.state, job.error, job.frames = s.state.value, s.error, s.frames.model_dump()
            job.owners = dict(getattr(s, "owners", None) or {})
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


def start_stack(root: Path, env: dict[str, str], scale: list[str] = ()) -> tuple[str, str]:
    """``fusemap up`` under ``root`` on free ports, ``scale`` (``SERVICE=N``) given to its
    ``--scale``: (the router endpoint, the API's URL)."""
    router, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    up = fusemap("up", "--dir", str(root), "--router", router, "--api-port", str(port), "--timeout", "240",
                 *[a for item in scale for a in ("--scale", item)], timeout=300, env=env)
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


def changed_by_lies(results: list[JobResult], kills: list[Kill], liars: int, frames: int) -> list[dict]:
    """The jobs a lie may have changed (none without liars): every job that ended ``cancelled``
    (the soak cancels none, and a kill cancels none), and, when nothing was killed, every job
    that did not end ``completed`` with all ``frames`` of its source in its map."""
    def whole(r: JobResult) -> bool:
        return r.state == "completed" and r.map_frames == frames and bool(r.map_complete) and r.frames.get("total") == frames

    if not liars:
        return []
    return [{"job": r.id, "source": r.source, "seed": r.seed, "state": r.state, "error": r.error,
             "map_frames": r.map_frames, "frames": r.frames}
            for r in results if r.state == "cancelled" or (not kills and not whole(r))]


def summarize(results: list[JobResult], kills: list[Kill], procs: dict, samples: list[dict], restarted: bool) -> dict:
    """Every number the soak reports, as one JSON-able dict (the lies and the refusals apart:
    :func:`lies_report`, :func:`refusals`)."""
    by_state: dict[str, int] = {}
    for r in results:
        by_state[r.state] = by_state.get(r.state, 0) + 1
    kills_by: dict[str, int] = {}
    for k in kills:
        kills_by[k.service] = kills_by.get(k.service, 0) + 1
    killed_procs: dict[str, int] = {}
    for k in kills:
        killed_procs[k.process] = killed_procs.get(k.process, 0) + 1
    owners: dict[str, dict[str, int]] = {}       # role -> instance -> jobs it owned at the end
    for r in results:
        for role, instance in sorted(r.owners.items()):
            owners.setdefault(role, {})[instance] = owners.setdefault(role, {}).get(instance, 0) + 1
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
        "jobs_by_owner": {role: dict(sorted(by.items())) for role, by in sorted(owners.items())},
        "rss_mb": {n: start_end_max(v) for n, v in series(samples, "rss_mb").items()},
        "state_bytes": {n: start_end_max(v) for n, v in series(samples, "state_bytes").items()},
    }


def print_report(s: dict, args, wall: float) -> None:
    f = s["frames"]
    print()
    print(f"machine: {describe()}")
    kills = (f"SIGKILL every {args.kill_every[0]:g}-{args.kill_every[1]:g} s among {' '.join(args.targets)}"
             if args.targets else "no SIGKILL")
    liars = (f"; {args.liars} lying peer{'s' if args.liars > 1 else ''} ({', '.join(LIAR_ROLES)}), a lie every "
             f"{args.lie_every[0]:g}-{args.lie_every[1]:g} s" if args.liars else "")
    print(f"soak: {s['jobs']} jobs of {args.frames} frames at {args.size}, mode {args.mode}, scenes "
          f"{' '.join(args.scenes)}, {args.concurrent} at a time; {kills}{liars} (seed {args.seed}); {wall:.0f} s"
          + (f"; scaled: {' '.join(args.scale)}" if args.scale else ""))
    print("jobs: " + ", ".join(f"{k} {v}" for k, v in sorted(s["by_state"].items())))
    print(f"frames: sent {f['sent']} of {f['total']}, in the maps {f['in_maps']}, fused {f['fused']}, "
          f"failed in fusion {f['failed']}, missing (named) {f['missing']}, re-sent {f['resent']}")
    print(f"frames lost SILENTLY: {s['lost_silently']} (goal 0)")
    print("jobs by owner (at the end): " + "; ".join(
        f"{role} " + ", ".join(f"{i} {n}" for i, n in by.items()) for role, by in s["jobs_by_owner"].items()))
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
    if s["lies"]["liars"]:
        print_lies(s)


def print_lies(s: dict) -> None:
    """The lies sent, what the services' counters say of them, and the jobs a lie changed."""
    lies, unknown = s["lies"], s["lies"]["unknown_job_frames"]
    reached = lies["reached_services"]
    total, through = sum(lies["by_kind"].values()), sum(reached.values())
    print(f"lies sent: {total} ({through} the router let through to the services, {total - through} it dropped); "
          "by kind (let through): " + ", ".join(f"{k} {n} ({reached[k]})" for k, n in lies["by_kind"].items()))
    print("lies by role: " + ", ".join(f"{k} {n}" for k, n in lies["by_role"].items())
          + (f"; puts that failed: {len(lies['put_errors'])}" if lies["put_errors"] else ""))
    print(f"frames of made-up jobs the router let through: {unknown['sent']} (nobody owns such a job: delivered to "
          f"no one), answered with a FrameError {unknown['answered']} (goal 0)"
          + (f" (at most {unknown['max_answer_s']:.2f} s: {unknown['example_error']})" if unknown["answered"] else ""))
    print("refused (services' counters): " + "; ".join(
        f"{counter} " + ", ".join(f"{svc} " + " ".join(f"{k}={v}" for k, v in sorted(by.items()))
                                  for svc, by in sorted(services.items()))
        for counter, services in s["refusals"].items() if services))
    print(f"jobs a lie changed: {len(s['changed_by_lies'])} (goal 0)")
    for j in s["changed_by_lies"]:
        print(f"  job {j['job']} {j['source']} seed {j['seed']}: {j['state']} (map {j['map_frames']} frames, "
              f"frames {j['frames']}): {j['error']}")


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
    ap.add_argument("--targets", nargs="*", default=list(TARGETS), help="services whose processes are killed "
                                                                        "(none: nothing is killed)")
    ap.add_argument("--kill-every", type=float, nargs=2, default=[8.0, 15.0], metavar=("LO", "HI"),
                    help="seconds between kills, uniform in [LO, HI]")
    ap.add_argument("--min-kills", type=int, default=0, help="run more jobs after --jobs until at least this "
                                                                "many kills have happened")
    ap.add_argument("--liars", type=int, default=0, help="lying peers, each with sessions of the bridge, api and "
                                                           "source roles")
    ap.add_argument("--lie-every", type=float, nargs=2, default=[0.2, 0.5], metavar=("LO", "HI"),
                    help="seconds between one liar's lies, uniform in [LO, HI]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sample-every", type=float, default=2.0, help="seconds between RSS / state samples")
    ap.add_argument("--job-timeout", type=float, default=600.0, help="seconds a job may take before it counts "
                                                                     "as not ended")
    ap.add_argument("--dir", help="the stack's folder (default: a temporary one, removed after)")
    ap.add_argument("--env", action="append", default=[], metavar="FUSEMAP_X=V",
                    help="a setting for every service of the stack")
    ap.add_argument("--scale", action="append", default=[], metavar="SERVICE=N",
                    help="instances of a service (fusemap up --scale), e.g. --scale fusion=2 --scale mapper=2")
    ap.add_argument("--json", help="write every number to this file")
    ap.add_argument("--plot", help="draw RSS and state size over time into this PNG")
    args = ap.parse_args(argv)
    if args.jobs < 1 or args.concurrent < 1 or not 0 < args.kill_every[0] <= args.kill_every[1]:
        ap.error("--jobs and --concurrent take >= 1, --kill-every LO HI takes 0 < LO <= HI")
    if args.liars < 0 or not 0 < args.lie_every[0] <= args.lie_every[1]:
        ap.error("--liars takes >= 0, --lie-every LO HI takes 0 < LO <= HI")
    bad = [e for e in args.env if "=" not in e]
    if bad:
        ap.error(f"--env takes NAME=VALUE, got {bad}")
    bad = [e for e in args.scale if "=" not in e or not e.split("=", 1)[1].isdigit() or int(e.split("=", 1)[1]) < 1]
    if bad:
        ap.error(f"--scale takes SERVICE=N with N >= 1, got {bad}")
    return args


def soak(args: argparse.Namespace, root: Path) -> dict:
    """Run the soak on a stack under ``root``; the report (:func:`summarize`, plus the samples and kills)."""
    env = dict(e.split("=", 1) for e in args.env)
    env.setdefault("FUSEMAP_LOG_LEVEL", "WARNING")
    t_up = time.monotonic()
    router, url = start_stack(root, env, args.scale)
    print(f"stack up in {time.monotonic() - t_up:.0f} s: {url} (router {router}, folder {root})", flush=True)
    try:
        t0 = time.monotonic()
        sampler = Sampler(root, args.sample_every, t0)
        killer = Killer(root, args.targets, tuple(args.kill_every), random.Random(args.seed), t0)
        compose_file = (read_state(root) or {}).get("compose_file")
        liars = [Liar(i, router, compose_file, url, tuple(args.lie_every), random.Random(f"{args.seed}-liar-{i}"))
                 for i in range(args.liars)]
        body = {"mode": args.mode, "options": {"frames": args.frames, "size": args.size}}
        jobs = Jobs(url, body, args.scenes, args.jobs, args.seed, args.concurrent, args.job_timeout,
                    more=lambda: len(killer.kills) < args.min_kills)
        results = jobs.specs
        sampler.start()
        killer.start()
        for liar in liars:
            liar.start()
        try:
            jobs.run()
        finally:
            killer.stop()
            for liar in liars:
                liar.stop()
            killer.join(timeout=10)
        restarted = wait_restarted(root, url, killer.kills)
        sampler.stop()
        wall = time.monotonic() - t0
        report = summarize(results, killer.kills, processes(root), sampler.samples, restarted)
        report["state_files"] = state_files(root)
        report["lies"] = lies_report(liars, tuple(args.lie_every))
        report["refusals"] = refusals(api_metrics(url))
        report["changed_by_lies"] = changed_by_lies(results, killer.kills, args.liars, args.frames)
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
    return 1 if report["lost_silently"] or report["not_ended"] or report["changed_by_lies"] else 0


if __name__ == "__main__":
    sys.exit(main())

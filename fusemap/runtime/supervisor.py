"""The supervisor of ``fusemap up``: keeps a local stack's processes running, as compose would.

``fusemap up`` starts a :class:`Supervisor` process (``python -m fusemap.runtime.supervisor``,
:func:`launch`) that outlives the command: it starts the stack (:class:`~fusemap.runtime.stack.Stack`),
then keeps each process running per its service's compose ``restart`` policy
(:class:`~fusemap.runtime.compose_plan.RestartPolicy`), waiting :class:`Backoff` delays (1 s
doubling to 30 s, back to 1 s after 10 s up) between restarts, and counts them. It records every
process (pid, alive, restarts, last exit code) in ``<dir>/stack.json``
(:mod:`fusemap.runtime.process_table`), which ``fusemap status`` reads, and answers the same on
the bus (:func:`proto.keys.supervisor`, which the API's ``/health`` asks). ``fusemap down``
(:func:`~fusemap.runtime.process_table.stop_recorded`) stops the supervisor first, which stops the
stack and restarts nothing. :func:`wait_up` is how ``fusemap up`` waits for the stack it launched.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from fusemap.runtime.bus import open_session
from fusemap.runtime.compose_plan import ProcessSpec, compose_path
from fusemap.runtime.logs import log_event, setup_logging
from fusemap.runtime.process_table import SUPERVISOR_MODULE, read_state
from fusemap.runtime.settings import ServiceSettings
from fusemap.runtime.settings import load as load_settings
from fusemap.runtime.stack import Stack, api_health, is_ready, python_path
from proto import keys

log = logging.getLogger("fusemap.runtime.supervisor")


@dataclass(frozen=True)
class Backoff:
    """The wait before each restart of one process, as compose's restart policy does it: ``first``
    seconds, doubled after each restart up to ``cap``; back to ``first`` once the process has
    stayed up ``reset_after`` seconds."""

    first: float = 1.0
    cap: float = 30.0
    reset_after: float = 10.0

    def delay(self, streak: int) -> float:
        """Seconds before the restart that follows ``streak`` earlier restarts in a row (0: the first)."""
        return min(self.cap, self.first * 2.0 ** min(streak, 64))


@dataclass
class ProcessState:
    """What the supervisor knows of one process: its pid, how often it was restarted, how it last
    exited (negative: killed by that signal), and what it is doing: ``running``, ``backoff``
    (dead, to be started again at ``restart_at``) or ``exited`` (its policy restarts it no more)."""

    spec: ProcessSpec
    pid: int
    started: float                          # time.time() of the last start
    state: str = "running"
    restarts: int = 0
    streak: int = 0                         # restarts in a row without staying up Backoff.reset_after
    last_exit: int | None = None
    exited: float | None = None             # time.time() of the last exit
    restart_at: float | None = None         # time.monotonic() of the next start, in backoff
    up_since: float = field(default_factory=time.monotonic)

    def view(self) -> dict:
        """The JSON form, as ``stack.json`` and the bus query give it."""
        return {"service": self.spec.service, "pid": self.pid, "alive": self.state == "running",
                "state": self.state, "restarts": self.restarts, "last_exit": self.last_exit,
                "policy": str(self.spec.restart), "started": round(self.started, 3),
                "exited": None if self.exited is None else round(self.exited, 3)}


def default_instance() -> str:
    """This supervisor's id on the bus: ``<host>-<pid>``, as one key chunk."""
    host = re.sub(r"[^A-Za-z0-9._-]", "-", socket.gethostname()).strip("-._") or "host"
    return f"{host}-{os.getpid()}"


class Supervisor:
    """Keeps a started :class:`Stack`'s processes running, per each one's compose ``restart``
    policy: a process that exits is started again after its :class:`Backoff` delay, and counted.

    :meth:`step` looks at every process once; :meth:`run` steps until :meth:`request_stop`,
    rewriting ``stack.json`` after each change. :meth:`announce` declares the supervisor's
    liveliness token and answers its state (:meth:`snapshot`, JSON) on :func:`proto.keys.supervisor`.
    """

    def __init__(self, stack: Stack, backoff: Backoff = Backoff(), instance: str | None = None):
        self.stack, self.backoff = stack, backoff
        self.instance = instance or default_instance()
        self.states: dict[str, ProcessState] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._session = self._token = self._queryable = None
        stack.meta["supervisor"] = {"pid": os.getpid(), "instance": self.instance, "started": round(time.time(), 3)}

    def adopt(self) -> None:
        """Watch every process the stack has started (call after :meth:`Stack.start`)."""
        specs = {s.name: s for s in self.stack.specs()}
        with self._lock:
            for name, p in self.stack.procs.items():
                self.states[name] = ProcessState(specs[name], p.pid, time.time())

    def step(self) -> bool:
        """Handle each process that exited, and start each whose backoff is over; whether anything changed."""
        changed = False
        for name, st in list(self.states.items()):
            if st.state == "running" and self.stack.procs[name].poll() is not None:
                self._exited(name, st, self.stack.procs[name].returncode)
                changed = True
            elif st.state == "backoff" and time.monotonic() >= st.restart_at and not self._stop.is_set():
                self._restart(name, st)
                changed = True
        return changed

    def _exited(self, name: str, st: ProcessState, code: int) -> None:
        with self._lock:
            st.last_exit, st.exited = code, time.time()
            if time.monotonic() - st.up_since >= self.backoff.reset_after:
                st.streak = 0
            if st.spec.restart.restarts(code, st.restarts):
                delay = self.backoff.delay(st.streak)
                st.state, st.restart_at = "backoff", time.monotonic() + delay
            else:
                delay, st.state = None, "exited"
        log_event(log, logging.INFO if code == 0 and delay is None else logging.WARNING, "process exited",
                  process=name, pid=st.pid, code=code,
                  restarts=st.restarts, policy=str(st.spec.restart), restart_in=delay)

    def _restart(self, name: str, st: ProcessState) -> None:
        try:
            p = self.stack.start_process(name)
        except OSError as e:               # the command cannot start: try again, later each time
            with self._lock:
                st.streak += 1
                st.restart_at = time.monotonic() + self.backoff.delay(st.streak)
            log_event(log, logging.ERROR, "restart failed", process=name, error=str(e))
            return
        with self._lock:
            st.pid, st.started, st.up_since, st.state, st.restart_at = p.pid, time.time(), time.monotonic(), "running", None
            st.restarts += 1
            st.streak += 1
        log_event(log, logging.WARNING, "process restarted", process=name, pid=p.pid, restarts=st.restarts)

    def snapshot(self) -> dict:
        """The supervisor and every process: pid, alive, state, restarts, last exit, policy."""
        with self._lock:
            return {"supervisor": self.stack.meta["supervisor"], "url": self.stack.url, "router": self.stack.router,
                    "processes": {n: st.view() for n, st in self.states.items()}, "updated": round(time.time(), 3)}

    def record(self) -> None:
        """Write ``stack.json``: what :meth:`Stack.record` writes, and :meth:`snapshot`'s processes."""
        snap = self.snapshot()
        self.stack.record(processes=snap["processes"], updated=snap["updated"])

    def announce(self, bus=None) -> None:
        """Answer :meth:`snapshot` on the bus and hold the supervisor's liveliness token
        (``bus``: a BusConfig; default, a client of the stack's router as the ``supervisor`` role)."""
        key = keys.supervisor(self.instance)
        self._session = open_session(bus or self.stack.bus("supervisor"))
        self._queryable = self._session.declare_queryable(key, self._answer)
        self._token = self._session.liveliness().declare_token(key)

    def _answer(self, query) -> None:
        try:
            query.reply(keys.supervisor(self.instance), json.dumps(self.snapshot()).encode())
        finally:
            query.drop()

    def run(self, interval: float = 0.2) -> None:
        """Step every ``interval`` seconds until :meth:`request_stop`."""
        self.record()
        while not self._stop.is_set():
            if self.step():
                self.record()
            self._stop.wait(interval)

    def request_stop(self, *_) -> None:
        """Stop :meth:`run` (safe from a signal handler); nothing is restarted after."""
        self._stop.set()

    def close(self) -> None:
        """Leave the bus (the stack is the caller's to stop)."""
        for d in (self._token, self._queryable):
            if d is not None:
                d.undeclare()
        if self._session is not None:
            self._session.close()
        self._session = self._token = self._queryable = None


def main(argv: list[str] | None = None) -> int:
    """``python -m fusemap.runtime.supervisor``: start the stack, supervise it until SIGTERM or
    SIGINT, then stop it."""
    ap = argparse.ArgumentParser(prog=f"python -m {SUPERVISOR_MODULE}", description=__doc__.splitlines()[0])
    ap.add_argument("--dir", required=True, help="the stack's folder: stack.json, logs, volumes")
    ap.add_argument("--router", required=True, help="endpoint the stack's router listens on, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--api-port", type=int, required=True, help="port the API listens on, on 127.0.0.1")
    ap.add_argument("--scale", default="{}", help="JSON: replicas by service (default: the compose file's)")
    ap.add_argument("--env", default="{}", help="JSON: more FUSEMAP_* values for every service")
    ap.add_argument("--compose-file", default=None,
                    help="the compose file (default: the working directory's docker-compose.yml)")
    args = ap.parse_args(argv)
    setup_logging(load_settings(ServiceSettings).log_level)
    stack = Stack(args.dir, args.router, args.api_port, json.loads(args.scale), json.loads(args.env), args.compose_file)
    sup = Supervisor(stack)
    signal.signal(signal.SIGTERM, sup.request_stop)
    signal.signal(signal.SIGINT, sup.request_stop)
    stack.record()                          # `fusemap down` finds the supervisor from now on
    try:
        stack.start()
        sup.adopt()
        try:
            sup.announce()
        except Exception as e:              # no bus answers: stack.json still says it all
            log_event(log, logging.ERROR, "supervisor not on the bus", error=str(e))
        sup.run()
    except (RuntimeError, TimeoutError, OSError) as e:
        log_event(log, logging.ERROR, "stack did not start", error=str(e))
        return 1
    finally:
        sup.close()
        stack.stop()
    return 0


def launch(root: str | os.PathLike, router: str, api_port: int, scale: dict[str, int] | None = None,
           extra_env: dict[str, str] | None = None, compose_file: str | os.PathLike | None = None) -> subprocess.Popen:
    """Start the supervisor of a stack under ``root`` as a process of its own (its own session:
    it outlives the caller), logging to ``<root>/logs/supervisor.log``. It runs in the compose
    file's folder, as the stack's processes do (``compose_file``: None is the working directory's)."""
    root = Path(root).resolve()
    compose_file = compose_path(compose_file)
    (root / "logs").mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", SUPERVISOR_MODULE, "--dir", str(root), "--router", router,
            "--api-port", str(api_port), "--scale", json.dumps(scale or {}), "--env", json.dumps(extra_env or {}),
            "--compose-file", str(compose_file)]
    env = {**os.environ, "PYTHONPATH": python_path(compose_file.parent)}
    with open(root / "logs" / "supervisor.log", "ab") as out:
        return subprocess.Popen(argv, env=env, cwd=compose_file.parent, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)


def wait_up(root: str | os.PathLike, supervisor: subprocess.Popen, workers: dict[str, int],
            timeout: float = 180.0, services=("coordinator", "fusion", "mapper", "source"), crash_loop: int = 3) -> dict:
    """Wait until the supervised stack under ``root`` is healthy; its ``/health``. RuntimeError when
    the supervisor exits or a process exits ``crash_loop`` times (or for good) before that."""
    end = time.monotonic() + timeout
    last: dict | None = None
    logs = Path(root).resolve() / "logs"
    while time.monotonic() < end:
        if supervisor.poll() is not None:
            raise RuntimeError(f"the supervisor exited with code {supervisor.returncode}; see {logs / 'supervisor.log'}")
        state = read_state(root) or {}
        for name, p in (state.get("processes") or {}).items():
            if p["restarts"] >= crash_loop or (p["state"] == "exited" and p["last_exit"] != 0):
                raise RuntimeError(f"{name} keeps exiting (last exit code {p['last_exit']}, {p['restarts']} "
                                   f"restarts); see {logs / (name + '.log')}")
        if state.get("url"):
            last = api_health(state["url"]) or last
            if is_ready(last, services, workers):
                return last
        time.sleep(0.5)
    raise TimeoutError(f"stack not healthy after {timeout:.0f} s: {last or {}}")


if __name__ == "__main__":
    sys.exit(main())

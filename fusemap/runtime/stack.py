"""The local stack: the compose file's services started and stopped as local processes.

:class:`Stack` runs what :func:`fusemap.runtime.compose_plan.plan` reads from the compose file
(the router first, :func:`~fusemap.runtime.compose_plan.router_spec`, then every service's
replicas), each in its own session with its log in ``<dir>/logs/<process>.log``, and records
their pids in ``<dir>/stack.json`` (:mod:`fusemap.runtime.process_table`). The compose file's
folder is the project directory, as for compose: every process runs there, with it first on
``PYTHONPATH`` (the images copy it to ``/app`` and put that on theirs), so the compose commands'
``python -m services.<name>.main`` import the project's own services.

A :class:`Stack` restarts nothing by itself (tests kill and start processes by hand); ``fusemap
up`` runs it under a supervisor (:mod:`fusemap.runtime.supervisor`) that keeps each process
running per its compose ``restart`` policy. :func:`stack_bus` is a bus client of a local stack's
router with the compose file's credentials.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

from fusemap.runtime.access import password_of
from fusemap.runtime.bus import DEFAULT_ROUTER, BusConfig
from fusemap.runtime.compose_plan import ProcessSpec, compose_path, plan, router_files, router_spec
from fusemap.runtime.process_table import DEFAULT_DIR, STATE_FILE, write_json


def stack_bus(router: str, role: str, compose_file: str | os.PathLike | None = None) -> BusConfig:
    """A client of a local stack's router on ``router``, logged in as ``role`` when the compose
    router's users' dictionary has it (the development credentials, or those of
    ``ZENOH_SECRETS_DIR``; whoever runs ``fusemap up`` can read them); a plain client when the
    router has no authentication or no such user. ``compose_file``: None is the working
    directory's."""
    users = router_files(compose_file)[1]
    try:
        password = password_of(role, users) if users else None
    except KeyError:
        password = None
    return BusConfig(mode="client", connect=[router], user=role if password else None, password=password)


def python_path(project_dir: Path) -> str:
    """``PYTHONPATH`` for a process of the stack: the project directory, then the caller's."""
    return os.pathsep.join([str(project_dir), *filter(None, [os.environ.get("PYTHONPATH")])])


def api_health(url: str | None, timeout: float = 5.0) -> dict | None:
    """The API's ``/health`` body (200 or 503), or None while it does not answer (in ``timeout`` seconds)."""
    if not url:
        return None
    try:
        with urllib.request.urlopen(url.rstrip("/") + "/health", timeout=timeout) as r:
            return json.loads(r.read())
    except urllib.error.HTTPError as e:
        try:
            return json.loads(e.read() or b"{}")
        except ValueError:
            return None
    except (urllib.error.URLError, OSError, ValueError):
        return None


def is_ready(health: dict | None, services=("coordinator", "fusion", "mapper", "source"), workers: dict[str, int] | None = None) -> bool:
    """Whether a ``/health`` body shows ``services`` alive and at least ``workers`` of each kind."""
    return health is not None and all(s in health.get("services", {}) for s in services) and \
        all(health.get("workers", {}).get(k, 0) >= n for k, n in (workers or {}).items())


def wait_router(endpoint: str, process: subprocess.Popen, timeout: float = 30.0, log: Path | None = None) -> None:
    """Wait until the router ``process`` accepts connections on ``endpoint`` (``tcp/host:port``;
    another kind of endpoint is not waited for); RuntimeError when it exits, naming its ``log``,
    TimeoutError after ``timeout`` seconds."""
    proto_, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if proto_ != "tcp" or not port.isdigit():
        return
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if process.poll() is not None:
            raise RuntimeError(f"the router exited with code {process.returncode}" + (f"; see {log}" if log else ""))
        try:
            socket.create_connection((host.strip("[]"), int(port)), timeout=1).close()
            return
        except OSError:
            time.sleep(0.1)
    raise TimeoutError(f"the router on {endpoint} did not listen within {timeout:.0f} s")


class Stack:
    """Start and stop a local stack; state (pids, logs, volumes) lives under ``root``.

    Unsupervised on its own: a process that dies stays dead (tests kill and restart processes
    by hand with :meth:`kill` and :meth:`start_process`); the supervisor
    (:class:`fusemap.runtime.supervisor.Supervisor`) restarts them. ``compose_file``: None is
    the one in the working directory (:func:`fusemap.runtime.compose.find`)."""

    def __init__(self, root: str | os.PathLike = DEFAULT_DIR, router: str = DEFAULT_ROUTER, api_port: int = 8000,
                 scale: dict[str, int] | None = None, extra_env: dict[str, str] | None = None,
                 compose_file: str | os.PathLike | None = None):
        self.root = Path(root).resolve()
        self.router, self.api_port, self.scale, self.extra_env = router, api_port, scale or {}, extra_env or {}
        self.compose_file = compose_path(compose_file)
        self.procs: dict[str, subprocess.Popen] = {}
        self.meta: dict = {}                  # more keys for stack.json (the supervisor's)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.api_port}"

    @property
    def state_file(self) -> Path:
        return self.root / STATE_FILE

    @property
    def project_dir(self) -> Path:
        """The compose file's folder: where every process runs, first on its ``PYTHONPATH``."""
        return self.compose_file.parent

    def specs(self) -> list[ProcessSpec]:
        """Every process of the stack: the router first, then the compose file's services."""
        return [router_spec(self.router, self.compose_file),
                *plan(self.root, self.router, self.api_port, self.scale, self.compose_file, self.extra_env)]

    def bus(self, role: str) -> BusConfig:
        """A client of the stack's router, logged in as ``role`` (:func:`stack_bus`)."""
        return stack_bus(self.router, role, self.compose_file)

    def spec(self, name: str) -> ProcessSpec:
        """The process called ``name`` (``router``, ``mapper-1``, ...)."""
        for s in self.specs():
            if s.name == name:
                return s
        raise KeyError(f"no process {name!r} in this stack")

    def _spawn(self, spec: ProcessSpec) -> subprocess.Popen:
        logs = self.root / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        full_env = {**os.environ, "PYTHONPATH": python_path(self.project_dir), **spec.env}
        out = open(logs / f"{spec.name}.log", "ab")
        try:
            p = subprocess.Popen(spec.argv, env=full_env, cwd=self.project_dir, stdout=out, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, start_new_session=True)
        finally:
            out.close()
        self.procs[spec.name] = p
        return p

    def start(self) -> None:
        """Start the router, wait until it listens, start every service; record the pids."""
        self.root.mkdir(parents=True, exist_ok=True)
        router, *services = self.specs()
        self._spawn(router)
        self._wait_router()
        for spec in services:
            self._spawn(spec)
        self.record()

    def record(self, **more) -> None:
        """Write ``stack.json``: the URL, the router, every process's pid, ``meta`` and ``more``."""
        self.root.mkdir(parents=True, exist_ok=True)
        write_json(self.state_file, {"url": self.url, "router": self.router, "compose_file": str(self.compose_file),
                                     "pids": {n: p.pid for n, p in self.procs.items()}, **self.meta, **more})

    def _wait_router(self, timeout: float = 30.0) -> None:
        """Wait until the router accepts connections: a service that starts first cannot connect
        and exits (zenoh's client open fails at once)."""
        wait_router(self.router, self.procs["router"], timeout, self.root / "logs" / "router.log")

    def start_process(self, name: str) -> subprocess.Popen:
        """(Re)start one process by its name, e.g. ``mapper-1``."""
        return self._spawn(self.spec(name))

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to one process's group and reap it; it is no longer the stack's."""
        p = self.procs.pop(name)
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            pass
        p.wait(timeout=10)

    def wait_healthy(self, timeout: float = 120.0, services=("coordinator", "fusion", "mapper", "source")) -> dict:
        """Wait until ``/health`` shows ``services`` and every detector replica; that body.
        RuntimeError as soon as a process exits, TimeoutError after ``timeout`` seconds."""
        end = time.monotonic() + timeout
        last: dict | None = None
        want = {k: n for k, n in self.replicas().items() if k.startswith("detector")}
        while time.monotonic() < end:
            for name, p in self.procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited with code {p.returncode}; see {self.root / 'logs' / (name + '.log')}")
            last = api_health(self.url) or last
            if is_ready(last, services, want):
                return last
            time.sleep(0.5)
        raise TimeoutError(f"stack not healthy after {timeout:.0f} s: {last or {}}")

    def replicas(self) -> dict[str, int]:
        """How many processes each compose service has in this stack."""
        out: dict[str, int] = {}
        for s in plan(self.root, self.router, self.api_port, self.scale, self.compose_file):
            out[s.service] = out.get(s.service, 0) + 1
        return out

    def stop(self) -> None:
        """SIGTERM every process (last started first), SIGKILL what is left after 10 s; forget
        the pids and remove ``stack.json``."""
        for name in reversed(list(self.procs)):
            p = self.procs[name]
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 10
        for name, p in list(self.procs.items()):
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
        self.procs.clear()
        self.state_file.unlink(missing_ok=True)

    def __enter__(self) -> "Stack":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

"""``fusemap up | down | status | health``: the local stack (``fusemap job``, its client, is :mod:`fusemap.cli.job`).

``fusemap up`` starts the stack's supervisor (:func:`fusemap.runtime.supervisor.launch`) for the
compose file of the working directory (or ``--file``), waits until ``/health`` is ready and
returns; the supervisor stays, restarting what dies per the compose ``restart`` policies.
``fusemap status`` prints what it records, and which fusion and mapper instance owns which
running job (the API's ``/health``, asked for :data:`OWNERS_TIMEOUT` seconds at most: the jobs are
partitioned over the instances, docs/deploy.md); ``fusemap down`` stops it. ``up`` notes the stack's
folder in ``./.fusemap/last-stack``, so ``status`` and ``down`` run from the same folder find it
without ``--dir`` (:func:`fusemap.runtime.process_table.default_dir`).
"""

from __future__ import annotations

import json
import signal
import socket
import sys
import time
from pathlib import Path

from fusemap.runtime import compose
from fusemap.runtime import health as health_check
from fusemap.runtime.compose_plan import compose_path, plan
from fusemap.runtime.process_table import (DEFAULT_DIR, default_dir, forget_stack, pid_alive, read_state,
                                           remember_stack, service_of, stop_recorded, supervisor_pid)
from fusemap.runtime.settings import ClientSettings, load
from fusemap.runtime.stack import Stack, api_health
from fusemap.runtime.supervisor import launch, wait_up
from proto import OWNER_ROLES

OWNERS_TIMEOUT = 3.0                          # seconds `status` waits for the API's /health
DIR_HELP = ("the stack's folder (default: the one the last 'fusemap up' run from this folder started, "
            f"else {DEFAULT_DIR})")


def register(sub) -> None:
    up = sub.add_parser("up", help="start the router and every service of the compose file as local processes")
    up.add_argument("--file", "-f", default=None, metavar="COMPOSE_FILE",
                    help="the compose file to run (default: compose.yaml, compose.yml, docker-compose.yaml or "
                         "docker-compose.yml in the working directory); its folder is where the processes run")
    up.add_argument("--dir", default=str(DEFAULT_DIR),
                    help=f"the stack's folder: logs, volumes, stack.json (default {DEFAULT_DIR})")
    up.add_argument("--router", default=None, metavar="ENDPOINT",
                    help="endpoint the stack's router listens on (default FUSEMAP_ROUTER, else tcp/127.0.0.1:7447)")
    up.add_argument("--api-port", type=int, default=8000, metavar="PORT",
                    help="port the API listens on, on 127.0.0.1 (default 8000)")
    up.add_argument("--scale", action="append", default=[], metavar="SERVICE=N",
                    help="replicas of a service, e.g. --scale detector2d=3 (default: the compose file's)")
    up.add_argument("--timeout", type=float, default=180.0, metavar="SECONDS",
                    help="seconds to wait for /health to show every service before giving up (default 180)")
    up.set_defaults(func=run_up)

    down = sub.add_parser("down", help="stop the local stack started by 'fusemap up' (its supervisor first)")
    down.add_argument("--dir", default=None, help=DIR_HELP)
    down.set_defaults(func=run_down)

    status = sub.add_parser("status", help="the local stack's processes: pid, alive, restarts, last exit code, and "
                                           "which fusion and mapper instance owns which running job (from the "
                                           "API's /health); exit 0 when the supervisor and every process are "
                                           "alive (or ended with 0, not to be restarted)")
    status.add_argument("--dir", default=None, help=DIR_HELP)
    status.add_argument("--json", action="store_true", help="print stack.json (alive checked now) as JSON")
    status.set_defaults(func=run_status)

    health = sub.add_parser("health", help="exit 0 when this host's instance of a service is alive on the bus")
    health.add_argument("--service", required=True, help="the service: detector2d, detector3d, fusion, mapper, "
                                                         "source or api")
    health.set_defaults(func=run_health)


def _fail(msg: str) -> int:
    print(f"fusemap: error: {msg}", file=sys.stderr)
    return 2


def parse_scale(items: list[str]) -> dict[str, int]:
    """``--scale SERVICE=N`` values as replicas by service; ValueError for anything else."""
    out = {}
    for item in items:
        name, sep, n = item.partition("=")
        if not sep or not n.isdigit() or int(n) < 1:
            raise ValueError(f"--scale takes SERVICE=N with N >= 1, got {item!r}")
        out[name] = int(n)
    return out


def stack_dir(given: str | None) -> Path:
    """The stack folder ``status`` and ``down`` act on: ``--dir`` when given, else
    :func:`~fusemap.runtime.process_table.default_dir` of the working directory."""
    return Path(given) if given is not None else default_dir()


def run_up(args) -> int:
    try:
        compose_file = compose_path(args.file)
        router = load(ClientSettings).router if args.router is None else args.router
        scale = parse_scale(args.scale)
        plan(args.dir, router, args.api_port, compose_file=compose_file)      # refuses what it cannot run
        names = set(compose.load(compose_file)["services"]) - {"router"}    # those with no replica too
        unknown = set(scale) - names
        if unknown:
            raise ValueError(f"unknown service(s) {sorted(unknown)}; services are {sorted(names)}")
    except ValueError as e:                         # a ComposeError too: no file, bad YAML
        return _fail(str(e))
    host, port = router.rsplit("/", 1)[-1].rsplit(":", 1)
    for p in (int(port), args.api_port):
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", p)) == 0:
                return _fail(f"port {p} is in use (is a stack already up? 'fusemap down' stops it)")
    stack = Stack(args.dir, router, args.api_port, scale, compose_file=compose_file)
    replicas = stack.replicas()
    workers = {k: n for k, n in replicas.items() if k.startswith("detector")}
    owners = {k: n for k, n in replicas.items() if k in OWNER_ROLES}
    supervisor = launch(args.dir, router, args.api_port, scale, compose_file=compose_file)
    remember_stack(args.dir)                        # `fusemap status` / `down` here find it without --dir
    try:
        end = time.monotonic() + args.timeout
        health = wait_up(args.dir, supervisor, workers, args.timeout)
        health = wait_replicas(stack.url, supervisor, owners, health, end)
    except (RuntimeError, TimeoutError) as e:
        supervisor.terminate()                      # it stops what it started
        try:
            supervisor.wait(timeout=40)
        except Exception:
            supervisor.kill()
        stop_recorded(args.dir)                     # anything left over
        forget_stack(args.dir)
        return _fail(str(e))
    workers = ", ".join(f"{k} x{n}" for k, n in health["workers"].items())
    print(f"FuseMap is up: {stack.url} (router {router}; {workers}); supervised (pid {supervisor.pid}): "
          f"'fusemap status' shows it, 'fusemap down' stops it (from this folder; elsewhere add "
          f"--dir {stack.root})")
    return 0


def wait_replicas(url: str, supervisor, replicas: dict[str, int], health: dict, end: float) -> dict:
    """Wait (until ``end``, a monotonic time) until ``/health`` shows every replica of the
    partitioned services (``replicas``: fusion and mapper by count), so that the first jobs are
    spread over all of them (an instance that joins later takes new jobs only); the last
    ``/health``. TimeoutError naming what is missing; RuntimeError when the supervisor exits."""
    def short(h: dict) -> dict[str, int]:
        return {s: n for s, n in replicas.items() if len((h.get("services") or {}).get(s, [])) < n}

    while short(health):
        if supervisor.poll() is not None:
            raise RuntimeError(f"the supervisor exited with code {supervisor.returncode}")
        if time.monotonic() > end:
            live = {s: len((health.get("services") or {}).get(s, [])) for s in short(health)}
            raise TimeoutError("stack not up in time: " + ", ".join(
                f"{live[s]} of {n} {s} instances alive" for s, n in short(health).items()))
        time.sleep(0.5)
        health = api_health(url) or health
    return health


def owner_rows(health: dict | None) -> list[dict] | None:
    """One row per live fusion and mapper instance (and any lost one still owning a running job):
    its service, instance and the running jobs it owns, from a ``/health`` body; None when the
    API did not answer or does not know (its coordinator did not answer in time)."""
    owners = (health or {}).get("owners")
    if owners is None:
        return None
    return [{"service": service, "instance": instance, "jobs": list(jobs)}
            for service in sorted(owners) for instance, jobs in sorted(owners[service].items())]


def run_down(args) -> int:
    root = stack_dir(args.dir)
    n = stop_recorded(root)
    forget_stack(root)
    print(f"stopped {n} processes" if n else f"no stack recorded in {root}")
    return 0


def _exit_text(code) -> str:
    """An exit code as ``status`` prints it: ``-`` (never exited), ``0``, ``3``, ``SIGKILL``."""
    if code is None:
        return "-"
    if code < 0:
        try:
            return signal.Signals(-code).name
        except ValueError:
            return f"signal {-code}"
    return str(code)


def status_rows(state: dict) -> list[dict]:
    """One row per process of a ``stack.json``, alive checked now (a stack without a supervisor
    has pids only: its restarts and exit codes are unknown)."""
    supervised = supervisor_pid(state) is not None
    procs = state.get("processes") or {n: {"pid": pid} for n, pid in state.get("pids", {}).items()}
    rows = []
    for name, p in procs.items():
        alive = pid_alive(p["pid"]) and (p.get("alive", True) or not supervised)
        rows.append({"process": name, "service": p.get("service") or service_of(name),
                     "pid": p["pid"], "alive": alive, "restarts": p.get("restarts"),
                     "last_exit": p.get("last_exit"), "policy": p.get("policy"), "state": p.get("state")})
    return rows


def run_status(args) -> int:
    root = stack_dir(args.dir)
    state = read_state(root)
    if state is None:
        print(f"no stack recorded in {root} ('fusemap up' starts one; --dir names another folder)")
        return 1
    sup = state.get("supervisor") or {}
    sup_alive = supervisor_pid(state) is not None
    rows = status_rows(state)
    health = api_health(state.get("url"), OWNERS_TIMEOUT)
    owners = owner_rows(health)
    if args.json:
        print(json.dumps({**state, "supervisor": {**sup, "alive": sup_alive}, "processes": {
            r["process"]: {k: v for k, v in r.items() if k != "process"} for r in rows},
            "owners": (health or {}).get("owners")}, indent=1))
    else:
        print(f"stack {root}: {state.get('url')}, router {state.get('router')}")
        if sup:
            print(f"supervisor: pid {sup.get('pid')}, " + ("running" if sup_alive else "NOT RUNNING: nothing is restarted"))
        else:
            print("supervisor: none (started without 'fusemap up': nothing is restarted)")
        print(f"{'SERVICE':<12} {'PROCESS':<14} {'PID':>7}  {'ALIVE':<5} {'RESTARTS':>8}  {'LAST EXIT':<9}  POLICY")
        for r in sorted(rows, key=lambda r: (r["service"] != "router", r["service"], r["process"])):
            restarts = "-" if r["restarts"] is None else str(r["restarts"])
            print(f"{r['service']:<12} {r['process']:<14} {r['pid']:>7}  {'yes' if r['alive'] else 'no':<5} "
                  f"{restarts:>8}  {_exit_text(r['last_exit']):<9}  {r['policy'] or '-'}")
        if owners is not None:
            print("running jobs by owner (the API's /health):")
            print(f"{'SERVICE':<12} {'INSTANCE':<14} {'JOBS':>4}  RUNNING JOBS")
            for o in owners:
                print(f"{o['service']:<12} {o['instance']:<14} {len(o['jobs']):>4}  {', '.join(o['jobs']) or '-'}")
        elif health is None:
            print(f"running jobs by owner: unknown (the API at {state.get('url')} did not answer in "
                  f"{OWNERS_TIMEOUT:g} s)")
        else:
            print("running jobs by owner: unknown (the API had no answer from the coordinator: it is not alive, or did not answer in time)")
    done = [r for r in rows if r["state"] == "exited" and r["last_exit"] == 0]     # ran once, as its policy says
    return 0 if sup_alive and all(r["alive"] or r in done for r in rows) else 1


def run_health(args) -> int:
    return health_check.main([args.service])

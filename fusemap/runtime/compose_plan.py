"""What ``fusemap up`` runs for a compose file: each service's replicas as local processes.

Each compose service runs its own ``command`` with its own ``environment``; only what names
the host changes: ``FUSEMAP_ZENOH_CONNECT`` points at the local router, a value naming a path in
a volume the service mounts names that path in the volume's folder here (named volume ``data``
on ``/data``: ``/data/x`` → ``<dir>/volumes/data/x``; a bind mount ``./models:/models``: the
project's ``models/``), ``FUSEMAP_API_PORT`` is the port asked for, ``FUSEMAP_INSTANCE`` names each replica, ``python`` is this interpreter,
and a value naming a mounted file ``secret`` or ``config`` (``/run/secrets/zenoh-password``)
names that file on this host (compose's ``${VAR:-default}`` in its ``file``, relative to the
compose file's folder). Replicas come from ``deploy.replicas``, or ``scale``; each process's
``restart`` is its service's compose ``restart`` (:class:`RestartPolicy`).

The router is not a compose command here: :func:`router_spec` runs a Python zenoh router
(:mod:`fusemap.runtime.router`) with the compose router's ``--config`` and that
configuration's users' dictionary (:func:`router_files`).

Every function takes the compose file as ``compose_file``; None is the one :func:`compose.find`
finds in the working directory.
"""

from __future__ import annotations

import json
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from fusemap.runtime import compose
from fusemap.runtime.process_table import service_of
from fusemap.runtime.settings import ApiSettings, ServiceSettings, env_name

RESTART_MODES = ("no", "always", "on-failure", "unless-stopped")

#: the module the router process runs (``python -m fusemap.runtime.router ENDPOINT ...``)
ROUTER_MODULE = "fusemap.runtime.router"


@dataclass(frozen=True)
class RestartPolicy:
    """A compose ``restart`` value: ``no`` (compose's default), ``always``, ``unless-stopped``, or
    ``on-failure`` with an optional most restarts (``on-failure:3``).

    ``always`` and ``unless-stopped`` act the same here: the only stop on purpose is ``fusemap
    down``, which stops the supervisor before the processes."""

    mode: str = "no"
    max_retries: int | None = None

    @classmethod
    def parse(cls, value, service: str = "?") -> "RestartPolicy":
        """The policy a compose ``restart`` value names (None or YAML's ``no``/false: ``no``);
        ValueError naming the service for anything else."""
        if value is None or value is False:
            return cls()
        mode, sep, n = str(value).strip().partition(":")
        if mode not in RESTART_MODES or (sep and (mode != "on-failure" or not n.isdigit())):
            raise ValueError(f"service {service!r}: restart must be one of {', '.join(RESTART_MODES)} "
                             f"or on-failure:N, got {value!r}")
        return cls(mode, int(n) if sep else None)

    def __str__(self) -> str:
        return self.mode if self.max_retries is None else f"{self.mode}:{self.max_retries}"

    def restarts(self, code: int, restarts: int) -> bool:
        """Whether a process that exited with ``code`` (negative: killed by that signal), restarted
        ``restarts`` times so far, is started again."""
        if self.mode == "no":
            return False
        if self.mode == "on-failure":
            return code != 0 and (self.max_retries is None or restarts < self.max_retries)
        return True


@dataclass
class ProcessSpec:
    """One local process of the stack: its name (``router``, ``mapper-1``), command line,
    environment (added to the caller's) and restart policy."""

    name: str
    argv: list[str]
    env: dict[str, str]
    restart: RestartPolicy = field(default_factory=RestartPolicy)

    @property
    def service(self) -> str:
        """The compose service this process is a replica of (``mapper-1`` → ``mapper``)."""
        return service_of(self.name)


def compose_path(compose_file: str | os.PathLike | None) -> Path:
    """``compose_file`` as an absolute path; None: the compose file of the working directory."""
    return compose.find() if compose_file is None else Path(compose_file).resolve()


def _volume_mounts(svc: dict, root: Path, base: Path) -> dict[str, str]:
    """Where a service's ``volumes`` are mounted in its container → their folders on this host: a
    named volume (``data:/data``) is ``<root>/volumes/<name>``, a bind mount (``./models:/models:ro``)
    its own folder, relative to the compose file's folder ``base``. Short and long syntax."""
    out = {}
    for v in svc.get("volumes") or []:
        if isinstance(v, dict):
            source, target, kind = v.get("source"), v.get("target"), v.get("type", "volume")
        else:
            source, _, rest = str(v).partition(":")
            target = rest.partition(":")[0]
            kind = "bind" if source.startswith((".", "/", "~")) else "volume"
        if not source or not target or kind not in ("volume", "bind"):
            continue                        # an anonymous volume, a tmpfs: nothing of this host's
        host = root / "volumes" / source if kind == "volume" else base / Path(_interpolate(source)).expanduser()
        out[target.rstrip("/") or "/"] = str(host.resolve())
    return out


def _volume_path(value: str, mounts: dict[str, str]) -> str:
    """A container path inside a mounted volume as the same path in that volume's folder here;
    any other value as it is."""
    for mount, host in mounts.items():
        if value == mount or value.startswith(mount.rstrip("/") + "/"):
            rest = value[len(mount):].lstrip("/")
            return str(Path(host) / rest) if rest else host
    return value


# the variables `fusemap up` sets for the host: where the router is, the API's port, replica ids
CONNECT = env_name(ServiceSettings, "zenoh_connect")
INSTANCE = env_name(ServiceSettings, "instance")
API_PORT, API_HOST = env_name(ApiSettings, "api_port"), env_name(ApiSettings, "api_host")


def _interpolate(value: str) -> str:
    """A compose value with ``${VAR}``, ``${VAR:-default}`` and ``${VAR-default}`` taken from the
    environment, as compose does (``:-``: the default also when VAR is empty)."""
    def one(m: re.Match) -> str:
        name, op, default = m.group(1), m.group(2), m.group(3) or ""
        v = os.environ.get(name)
        if op == ":-":
            return v or default
        if op == "-":
            return default if v is None else v
        return v or ""
    return re.sub(r"\$\{(\w+)(:?-)?([^}]*)\}", one, value)


def _file_mounts(doc: dict, svc: dict, base: Path) -> dict[str, str]:
    """Where a service's file ``secrets`` and ``configs`` are mounted in its container (secrets
    on ``/run/secrets/<target>``, configs on ``/<target>`` unless given a path) → their files on
    this host (``file:`` of the top-level entry, with compose's ``${VAR:-default}``, relative to
    the compose file's folder). Secrets and configs without a ``file`` are left out."""
    out = {}
    for kind, where in (("secrets", "/run/secrets/"), ("configs", "/")):
        top = doc.get(kind) or {}
        for item in svc.get(kind) or []:
            source = item if isinstance(item, str) else item["source"]
            target = source if isinstance(item, str) else item.get("target", source)
            f = (top.get(source) or {}).get("file")
            if f is not None:
                path = Path(_interpolate(str(f)))
                out[target if target.startswith("/") else where + target] = str((base / path).resolve())
    return out


def _host_env(svc: dict, router: str, api_port: int, instance: str, volumes: dict[str, str],
              files: dict[str, str]) -> dict[str, str]:
    """A compose service's environment with the host-specific values of one local replica: a
    value naming a path in a mounted volume names it in that volume's folder here, one naming a
    mounted secret or config file names that file (``volumes``, ``files``: container path →
    host path), and one naming the API by its compose name (``http://api:8000``) names this
    stack's API."""
    env = {k: str(v) for k, v in (svc.get("environment") or {}).items()}
    env[CONNECT] = router
    for key, value in env.items():
        env[key] = files[value] if value in files else _volume_path(value, volumes)
    if API_PORT in env:
        env[API_PORT] = str(api_port)
        env[API_HOST] = "127.0.0.1"
    for key, value in env.items():                  # the API by its compose name (the ROS 2 bridge's)
        if re.fullmatch(r"https?://api(:\d+)?/?", value):
            env[key] = f"http://127.0.0.1:{api_port}"
    env[INSTANCE] = instance
    return env


def plan(root: str | os.PathLike, router: str, api_port: int = 8000, scale: dict[str, int] | None = None,
         compose_file: str | os.PathLike | None = None, extra_env: dict[str, str] | None = None) -> list[ProcessSpec]:
    """The processes of the compose file's services (router excluded), in file order, for a
    stack whose state lives under ``root``."""
    root = Path(root).resolve()
    path = compose_path(compose_file)
    doc = compose.load(path)
    specs = []
    for name, svc in doc["services"].items():
        if name == "router":
            continue
        command = list(svc["command"])
        if command and command[0] == "python":
            command[0] = sys.executable
        replicas = (scale or {}).get(name, (svc.get("deploy") or {}).get("replicas", 1))
        volumes, files = _volume_mounts(svc, root, path.parent), _file_mounts(doc, svc, path.parent)
        policy = RestartPolicy.parse(svc.get("restart"), name)
        for r in range(int(replicas)):
            env = _host_env(svc, router, api_port, f"{name}-{r + 1}", volumes, files)
            env.update(extra_env or {})
            specs.append(ProcessSpec(f"{name}-{r + 1}", command, env, policy))
    return specs


def router_files(compose_file: str | os.PathLike | None = None) -> tuple[str | None, str | None]:
    """The compose router's configuration file (its ``--config``) and users' dictionary (the
    configuration's ``transport/auth/usrpwd/dictionary_file``) as files on this host; None for
    what it does not have."""
    path = compose_path(compose_file)
    doc = compose.load(path)
    svc = doc["services"].get("router") or {}
    command = [str(c) for c in svc.get("command") or []]
    if "--config" not in command or command.index("--config") + 1 >= len(command):
        return None, None
    mounts = _file_mounts(doc, svc, path.parent)
    config = command[command.index("--config") + 1]
    config = mounts.get(config, config)
    try:
        users = json.loads(zenoh.Config.from_file(config).get_json("transport/auth/usrpwd/dictionary_file"))
    except Exception:                       # no such key (no authentication)
        users = None
    return config, None if users is None else mounts.get(users, users)


def router_spec(router: str, compose_file: str | os.PathLike | None = None) -> ProcessSpec:
    """The local router: a Python zenoh router on ``router`` (:mod:`fusemap.runtime.router`),
    with the compose router's configuration and users' dictionary (access control,
    authentication) and ``restart``."""
    path = compose_path(compose_file)
    svc = compose.load(path)["services"].get("router") or {}
    config, users = router_files(path)
    argv = [sys.executable, "-m", ROUTER_MODULE, router]
    argv += ["--config", config] if config else []
    argv += ["--users", users] if users else []
    return ProcessSpec("router", argv, {}, RestartPolicy.parse(svc.get("restart"), "router"))

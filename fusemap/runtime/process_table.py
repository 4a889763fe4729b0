"""The local stack's process table: ``<dir>/stack.json``, the pids in it, and stopping them.

A stack started by :class:`fusemap.runtime.stack.Stack` records its URL, router and every
process's pid in ``<dir>/stack.json`` (written whole, so a reader never sees half of it); under a
supervisor the file also holds the supervisor's pid and each process's state, restarts and last
exit code (:mod:`fusemap.runtime.supervisor`). ``fusemap status`` reads it, ``fusemap down``
stops what it names (:func:`stop_recorded`).

``fusemap up`` also leaves a pointer in the folder it was run from, ``.fusemap/last-stack``,
naming the stack folder it started (:func:`remember_stack`), so that ``fusemap status`` and
``fusemap down`` run there without ``--dir`` find that stack (:func:`default_dir`).

It imports only the standard library.
"""

from __future__ import annotations

import json
import os
import re
import signal
import time
from pathlib import Path

STATE_FILE = "stack.json"
#: the stack folder ``fusemap up`` uses unless given ``--dir``, relative to the working directory
DEFAULT_DIR = Path(".fusemap")
#: the file, under :data:`DEFAULT_DIR`, that names the stack folder ``fusemap up`` last started
LAST_STACK = "last-stack"
#: the module the supervisor process runs; a recorded pid is the supervisor's only if it runs this
SUPERVISOR_MODULE = "fusemap.runtime.supervisor"


def service_of(process: str) -> str:
    """The compose service a process is a replica of (``mapper-1`` → ``mapper``, ``router`` → ``router``)."""
    return process.rsplit("-", 1)[0] if re.search(r"-\d+$", process) else process


def write_json(path: Path, doc: dict) -> None:
    """Write ``doc`` to ``path`` whole or not at all (a reader never sees half a file)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)


def read_state(root: str | os.PathLike = DEFAULT_DIR) -> dict | None:
    """``<root>/stack.json``, or None when no stack is recorded there."""
    try:
        return json.loads((Path(root) / STATE_FILE).read_text())
    except FileNotFoundError:
        return None


def remember_stack(root: str | os.PathLike, here: str | os.PathLike = ".") -> Path:
    """Record in ``<here>/.fusemap/last-stack`` that the stack folder is ``root`` (absolute);
    the pointer's path."""
    pointer = Path(here) / DEFAULT_DIR / LAST_STACK
    pointer.parent.mkdir(parents=True, exist_ok=True)
    pointer.write_text(str(Path(root).resolve()) + "\n")
    return pointer


def last_stack(here: str | os.PathLike = ".") -> Path | None:
    """The stack folder ``fusemap up`` last started from ``here``, or None when it recorded none."""
    try:
        text = (Path(here) / DEFAULT_DIR / LAST_STACK).read_text().strip()
    except FileNotFoundError:
        return None
    return Path(text) if text else None


def forget_stack(root: str | os.PathLike, here: str | os.PathLike = ".") -> None:
    """Remove ``here``'s pointer when it names the stack folder ``root`` (that stack is down)."""
    if last_stack(here) == Path(root).resolve():
        (Path(here) / DEFAULT_DIR / LAST_STACK).unlink(missing_ok=True)


def default_dir(here: str | os.PathLike = ".") -> Path:
    """The stack folder ``fusemap status`` and ``down`` use without ``--dir``: the one the last
    ``fusemap up`` run from ``here`` started, else ``.fusemap``."""
    return last_stack(here) or DEFAULT_DIR


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs: one that exited and waits to be reaped (a zombie) does not;
    a child of ours that exited is reaped."""
    try:
        if os.waitpid(pid, os.WNOHANG)[0] == pid:
            return False
    except ChildProcessError:
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:                                    # Linux: the state after the command's ")" in /proc/PID/stat
        return Path(f"/proc/{pid}/stat").read_bytes().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):
        return True


def _is_supervisor(pid: int) -> bool:
    """Whether ``pid`` is a supervisor's process (a recorded pid can have been reused since)."""
    try:
        return SUPERVISOR_MODULE.encode() in Path(f"/proc/{pid}/cmdline").read_bytes()
    except FileNotFoundError:
        return not Path("/proc/self").exists() and pid_alive(pid)
    except OSError:
        return pid_alive(pid)


def supervisor_pid(state: dict | None) -> int | None:
    """The pid of the live supervisor a ``stack.json`` names, or None (none, or it is gone)."""
    pid = ((state or {}).get("supervisor") or {}).get("pid")
    return pid if pid and pid_alive(pid) and _is_supervisor(pid) else None


def wait_gone(pid: int, timeout: float) -> bool:
    """Wait up to ``timeout`` seconds for process ``pid`` to end; whether it did."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if not pid_alive(pid):
            return True
        time.sleep(0.1)
    return not pid_alive(pid)


def stop_recorded(root: str | os.PathLike = DEFAULT_DIR) -> int:
    """Stop the stack recorded in ``root/stack.json`` (``fusemap down``); returns processes stopped.

    The supervisor first (SIGTERM: it stops what it runs and restarts nothing); then whatever the
    record still lists (a supervisor that died, or a stack without one)."""
    f = Path(root) / STATE_FILE
    state = read_state(root)
    if state is None:
        return 0
    count = len(state.get("pids", {}))
    sup = supervisor_pid(state)
    if sup is not None:
        os.kill(sup, signal.SIGTERM)
        if not wait_gone(sup, 30):
            os.kill(sup, signal.SIGKILL)
            wait_gone(sup, 5)
        state = read_state(root)           # gone when the supervisor stopped everything itself
        if state is None:
            return count
    pids = state.get("pids", {})
    for pid in pids.values():
        try:
            os.killpg(pid, signal.SIGTERM)
        except (ProcessLookupError, PermissionError):
            pass
    deadline = time.monotonic() + 10
    for pid in pids.values():
        if not wait_gone(pid, max(0.0, deadline - time.monotonic())):
            try:
                os.killpg(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    f.unlink(missing_ok=True)
    return max(count, len(pids))

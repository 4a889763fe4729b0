"""The local stack's router: a Python zenoh session in router mode, until SIGTERM or SIGINT.

``python -m fusemap.runtime.router ENDPOINT [--config FILE] [--users FILE]`` listens on
``ENDPOINT`` (``tcp/127.0.0.1:7447``); with ``--config`` (the compose router's configuration,
``deploy/zenoh/router.json5``) it enforces that configuration's access control, and with
``--users`` authenticates against that ``user:password`` file
(:func:`fusemap.runtime.bus.open_router`). ``fusemap up`` runs it as the stack's ``router``
process (:func:`fusemap.runtime.compose_plan.router_spec`); under Docker the router is the
``eclipse/zenoh`` image instead.

Refused logins: the router logs one warning ``login_refused`` per session it refuses at login
(a wrong password, an unknown user, no credentials), with ``user`` (the name the client sent;
none without credentials), ``remote`` (the client's locator), ``reason`` (``wrong_password``,
``unknown_user``, ``no_credentials``, ``malformed``) and ``detail`` (zenoh's words), and
nothing for good logins. zenoh says so only in its own log, at debug on the target
:data:`LOGIN_TARGET` (``UsrPwd extension - Recv OpenSyn. Invalid password.``), naming neither the
user nor the remote; its trace lines on that target, one per handshake step, carry the remote
and the user. So the router turns that one target on at trace, reads zenoh's log where
zenoh-python writes it (this process's stdout) and turns it into those warnings
(:class:`LoginLog`). The handshake lines go nowhere: they hold the login's nonce and HMAC.
``RUST_LOG``, when set, adds its directives to that filter (the more specific directive wins,
so the target stays at trace); the lines of other targets then reach stderr as zenoh writes them.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import signal
import sys
import threading

import zenoh

from fusemap.runtime.bus import open_router
from fusemap.runtime.logs import log_event, setup_logging
from fusemap.runtime.settings import ServiceSettings, SettingsError, load

log = logging.getLogger("fusemap.runtime.router")

#: zenoh's target of the accepting side of a session's handshake (zenoh 1.10)
LOGIN_TARGET = "zenoh_transport::unicast::establishment::accept"
#: the zenoh log filter of the router process: that target only, trace for the handshake steps
ZENOH_LOG_FILTER = f"{LOGIN_TARGET}=trace"

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
# "2026-12-24T17:45:42.024762Z DEBUG acc-0 ThreadId(05) zenoh_transport::...::accept: message"
_LINE = re.compile(r"\S+\s+(?:TRACE|DEBUG|INFO|WARN|ERROR)\s+(?P<thread>(?:\S+ )?ThreadId\(\d+\))\s+"
                   r"(?P<target>[\w:]+): (?P<msg>.*)")
_STEP = re.compile(r"Establishment Accept (?P<step>InitSyn|OpenSyn): \S+ => (?P<remote>\S+)\. Received: ")
_REFUSED = re.compile(r"(?P<detail>UsrPwd extension - Recv (?:InitSyn|OpenSyn)\. (?P<why>.*?))(?: at \S+:\d+\.)?")
REASONS = {"Invalid password.": "wrong_password", "Invalid user.": "unknown_user",
           "Expected extension.": "no_credentials", "Decoding error.": "malformed"}
MAX_USER = 64          # characters of a user name logged: the client chooses it


class LoginLog:
    """zenoh's log lines in, refused logins out; no I/O.

    :meth:`feed` takes one line as zenoh-python writes it and returns ``(ours, refused)``: whether
    the line is of :data:`LOGIN_TARGET` (the caller drops those), and the fields of a refused
    login when the line reports one. A handshake runs on one zenoh thread from its first message
    to its verdict, and the verdict names no one: the remote (``InitSyn``) and the user
    (``OpenSyn``) are kept per thread from the step lines before it."""

    def __init__(self) -> None:
        self._handshakes: dict[str, dict] = {}

    def feed(self, line: str) -> tuple[bool, dict | None]:
        m = _LINE.fullmatch(_ANSI.sub("", line).strip())
        if m is None or m["target"] != LOGIN_TARGET:
            return False, None
        msg, thread = m["msg"], m["thread"]
        step = _STEP.match(msg)
        if step is not None:                  # InitSyn opens a handshake; OpenSyn carries the user
            user = usrpwd_user(msg) if step["step"] == "OpenSyn" else None
            self._handshakes[thread] = {"remote": step["remote"], "user": user}
            return True, None
        refused = _REFUSED.fullmatch(msg)
        if refused is None:
            if msg.startswith("New transport link accepted"):
                self._handshakes.pop(thread, None)
            return True, None
        seen = self._handshakes.pop(thread, {})
        return True, {"user": seen.get("user"), "remote": seen.get("remote"),
                      "reason": REASONS.get(refused["why"], "refused"), "detail": refused["detail"]}


def usrpwd_user(open_syn_line: str) -> str | None:
    """The user name in the trace line of a received ``OpenSyn``: its ``ext_auth`` value, printed
    as hex bytes, is a list of extensions (a header byte: the id in bits 0-3, the encoding in bits
    5-6, "another follows" in bit 7; a ZBuf value is a length, then bytes); user/password is id 2,
    its value the user's length and bytes, then the HMAC's. None where there is none."""
    start = open_syn_line.find("ext_auth: Some(")
    if start < 0:
        return None
    begin = open_syn_line.find("slices: [", start)
    end = open_syn_line.find("]]", begin)
    if begin < 0 or end < 0:
        return None
    data = bytes(int(h, 16) for h in re.findall(r"\b[0-9a-f]{2}\b", open_syn_line[begin:end]))
    try:
        i = 0
        while i < len(data):
            header, i = data[i], i + 1
            value = None
            if header & 0x60 == 0x20:                         # a z64
                _, i = _zint(data, i)
            elif header & 0x60 == 0x40:                       # a ZBuf
                n, i = _zint(data, i)
                value, i = data[i:i + n], i + n
            elif header & 0x60:
                return None
            if header & 0x0F == 2 and value is not None:
                n, j = _zint(value, 0)
                return value[j:j + n].decode("utf-8", "replace")[:MAX_USER]
            if not header & 0x80:
                return None
    except IndexError:
        return None
    return None


def _zint(data: bytes, i: int) -> tuple[int, int]:
    """A LEB128 integer at ``data[i]``: (value, the index after it)."""
    n = shift = 0
    while True:
        b, i = data[i], i + 1
        n |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return n, i


def watch_logins() -> None:
    """Log a warning per refused login (:class:`LoginLog`) from zenoh's log, for the rest of this
    process: zenoh-python writes its log to file descriptor 1, which becomes a pipe read by a
    thread; Python's own ``sys.stdout`` stays where it was. Call before the session opens."""
    sys.stdout.flush()
    read_end, write_end = os.pipe()
    kept = os.dup(1)
    os.dup2(write_end, 1)
    os.close(write_end)
    sys.stdout = open(kept, "w", buffering=1, closefd=True)
    rust_log = os.environ.get("RUST_LOG", "").strip()        # zenoh's own variable, read by zenoh
    os.environ["RUST_LOG"] = f"{rust_log},{ZENOH_LOG_FILTER}" if rust_log else ZENOH_LOG_FILTER
    zenoh.try_init_log_from_env()
    threading.Thread(target=_read_zenoh_log, args=(read_end,), name="zenoh-log", daemon=True).start()


def _read_zenoh_log(fd: int) -> None:
    logins = LoginLog()
    with open(fd, encoding="utf-8", errors="replace") as lines:
        for line in lines:                   # never stop reading: zenoh would block on a full pipe
            try:
                ours, refused = logins.feed(line)
                if refused is not None:
                    log_event(log, logging.WARNING, "login_refused", **refused)
                elif not ours:
                    sys.stderr.write(line)
            except Exception:
                log.exception("a line of zenoh's log not handled")


def serve(endpoint: str, config: str | None = None, users: str | None = None) -> None:
    """Run a router on ``endpoint`` until SIGTERM or SIGINT, then close it."""
    stop = threading.Event()               # before the session opens: it takes logins before open returns
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    watch_logins()
    session = open_router([endpoint], config, users)
    try:
        while not stop.wait(1.0):           # a timed wait: the signal handlers run in between
            pass
    finally:
        session.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fusemap.runtime.router", description=__doc__.splitlines()[0])
    ap.add_argument("endpoint", help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--config", help="zenoh JSON5 router configuration (its access control), e.g. deploy/zenoh/router.json5")
    ap.add_argument("--users", help="user:password file the router authenticates sessions against")
    args = ap.parse_args(argv)
    try:
        setup_logging(load(ServiceSettings).log_level)
    except SettingsError as e:
        print(f"fusemap router: error: {e}", file=sys.stderr)
        return 2
    serve(args.endpoint, args.config, args.users)
    return 0


if __name__ == "__main__":
    sys.exit(main())

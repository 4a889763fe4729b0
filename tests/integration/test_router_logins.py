"""The local stack's router process (``python -m fusemap.runtime.router``, as ``fusemap up`` runs
it, with the shipped configuration and a users' dictionary) logs one structured warning per
refused login: a wrong password, an unknown user and no credentials at all, each naming the user
the client sent (none without credentials), the client's locator and the reason; good logins, and
everything else zenoh does, log nothing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from fusemap.runtime.access import write_credentials
from fusemap.runtime.bus import BusConfig, open_session
from fusemap.runtime.compose_plan import ROUTER_MODULE
from tests.conftest import free_port, session_factory
from tests.waiting import wait_until

REPO = Path(__file__).resolve().parents[2]
ROUTER_CONFIG = REPO / "deploy" / "zenoh" / "router.json5"


@pytest.fixture
def router_process(tmp_path):
    """(endpoint, passwords, lines, stop): the router process on a free loopback port, knowing the
    passwords just written; ``lines`` collects what it writes on stdout and stderr, all of it once
    ``stop()`` (SIGTERM, then wait for it to exit) returns."""
    folder = tmp_path / "secrets"
    passwords = write_credentials(folder)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"} | {"FUSEMAP_LOG_LEVEL": "WARNING"}
    proc = subprocess.Popen([sys.executable, "-m", ROUTER_MODULE, endpoint, "--config", str(ROUTER_CONFIG),
                             "--users", str(folder / "users.txt")],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    readers = [threading.Thread(target=lambda s=s: lines.extend(s), daemon=True) for s in (proc.stdout, proc.stderr)]
    for r in readers:
        r.start()

    def stop() -> int:
        proc.terminate()
        code = proc.wait(10)
        for r in readers:
            r.join(5)
        return code

    try:
        yield endpoint, passwords, lines, stop
    finally:
        if proc.poll() is None:
            stop()


def refusals(lines: list[str]) -> list[dict]:
    out = []
    for line in list(lines):
        try:
            entry = json.loads(line)
        except ValueError:
            continue
        if isinstance(entry, dict) and entry.get("msg") == "login_refused":
            out.append(entry)
    return out


def opens(config: BusConfig) -> bool:
    try:
        open_session(config).close()
        return True
    except zenoh.ZError:
        return False


def test_each_refused_login_is_one_warning_naming_the_user_and_good_logins_log_nothing(router_process):
    endpoint, passwords, lines, stop = router_process
    good = BusConfig(connect=[endpoint], user="mapper", password=passwords["mapper"])
    wait_until(lambda: opens(good), 10, interval=0.1, what="a good login to the router process")
    attempts = [  # (the user the event names, why, the refused login)
        ("mapper", "wrong_password", BusConfig(connect=[endpoint], user="mapper", password=passwords["source"])),
        ("intruder", "unknown_user", BusConfig(connect=[endpoint], user="intruder", password="guess")),
        (None, "no_credentials", BusConfig(connect=[endpoint]))]
    with session_factory() as make:
        held = make(good)                         # a session that stays open through the refusals
        for _, _, config in attempts:
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                open_session(config).close()
        held.put("fusemap/metrics/mapper/m1", b"x")
    events = wait_until(lambda: found if len(found := refusals(lines)) >= len(attempts) else None, 10,
                        what=lambda: f"one login_refused per refused login (the router wrote {lines!r})")
    assert opens(good)                            # a good login after the refusals, too
    assert stop() == 0

    assert [(e["user"], e["reason"]) for e in events] == [(user, reason) for user, reason, _ in attempts]
    for e in events:
        assert e["level"] == "warning" and e["logger"] == "fusemap.runtime.router"
        assert e["remote"].startswith("tcp/127.0.0.1:") and e["remote"] != endpoint
        assert e["detail"].startswith("UsrPwd extension - Recv ")
    assert len({e["remote"] for e in events}) == len(attempts)      # each from its own connection
    # and nothing else: not the good logins, not the handshakes of the refused ones, no zenoh log
    assert len(lines) == len(attempts) and refusals(lines) == events, lines

"""The local stack's router: a Python zenoh session in router mode, until SIGTERM or SIGINT.

``python -m fusemap.runtime.router ENDPOINT [--config FILE] [--users FILE]`` listens on
``ENDPOINT`` (``tcp/127.0.0.1:7447``); with ``--config`` (the compose router's configuration,
``deploy/zenoh/router.json5``) it enforces that configuration's access control, and with
``--users`` authenticates against that ``user:password`` file
(:func:`fusemap.runtime.bus.open_router`). ``fusemap up`` runs it as the stack's ``router``
process (:func:`fusemap.runtime.compose_plan.router_spec`); under Docker the router is the
``eclipse/zenoh`` image instead.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from fusemap.runtime.bus import open_router


def serve(endpoint: str, config: str | None = None, users: str | None = None) -> None:
    """Run a router on ``endpoint`` until SIGTERM or SIGINT, then close it."""
    session = open_router([endpoint], config, users)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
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
    serve(args.endpoint, args.config, args.users)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The zenoh bus: session configuration, sessions, the router, and the put every service uses.

The configuration comes from the ``FUSEMAP_ZENOH_*`` settings (read once, by
:class:`fusemap.runtime.settings.ServiceSettings`, whose :meth:`~fusemap.runtime.settings.ServiceSettings.bus`
builds a :class:`BusConfig`; this module reads no settings, the settings build on it): the
session mode (``client`` by default), the endpoints to connect to (default
``tcp/127.0.0.1:7447``, the local router), to listen on (routers), or a zenoh JSON5 file that
replaces all of these; and the bus credentials (``FUSEMAP_ZENOH_USER`` and the password
in ``FUSEMAP_ZENOH_PASSWORD_FILE``: zenoh's user/password authentication, added to a configuration
file too). The router of ``docker-compose.yml`` authenticates every session and lets each user
(a role: api, source, fusion, mapper, detector2d, detector3d, bridge, admin) use only its own keys:
:mod:`fusemap.runtime.access` and docs/security.md.

Multicast scouting is off unless a configuration file turns it on: services find each other
through the router they connect to, which also works across hosts and containers.

Who is alive is :mod:`fusemap.runtime.liveness`; load-balanced requests to detector workers are
:mod:`fusemap.runtime.dispatch`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

import zenoh

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


@dataclass
class BusConfig:
    mode: str = "client"
    connect: list[str] = field(default_factory=lambda: [DEFAULT_ROUTER])
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None
    user: str | None = None            # zenoh user/password authentication: who this session is
    password: str | None = field(default=None, repr=False)

    def zenoh_config(self):
        if self.config_file:
            c = zenoh.Config.from_file(self.config_file)
        else:
            c = zenoh.Config()
            c.insert_json5("mode", json.dumps(self.mode))
            c.insert_json5("scouting/multicast/enabled", "false")
            if self.connect:
                c.insert_json5("connect/endpoints", json.dumps(self.connect))
            if self.listen:
                c.insert_json5("listen/endpoints", json.dumps(self.listen))
        if self.user:
            c.insert_json5("transport/auth/usrpwd/user", json.dumps(self.user))
            c.insert_json5("transport/auth/usrpwd/password", json.dumps(self.password or ""))
        return c


def open_session(config: BusConfig):
    """A zenoh session per ``config`` (a service's: ``settings.bus()``, the ``FUSEMAP_ZENOH_*``
    settings it read). Close it when done."""
    return zenoh.open(config.zenoh_config())


def open_router(listen: list[str], config_file: str | None = None, users_file: str | None = None):
    """A zenoh session in router mode listening on ``listen`` (the local stack's router).

    ``config_file``: a router configuration such as ``deploy/zenoh/router.json5`` (its access
    control), with its listen endpoints replaced by ``listen`` and, given ``users_file``, its
    user/password dictionary by that file (``user:password`` lines). Without it: a router that
    takes any client and lets it use any key."""
    if config_file is None:
        return open_session(BusConfig(mode="router", connect=[], listen=list(listen)))
    c = zenoh.Config.from_file(str(config_file))
    c.insert_json5("mode", json.dumps("router"))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if users_file is not None:
        c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users_file)))
    return zenoh.open(c)


def publish(session, key: str, payload: bytes) -> None:
    """Put with congestion control BLOCK: a frame, a result or a control must never be dropped
    because a queue was momentarily full (zenoh's default for puts is DROP). Back-pressure is
    bounded upstream (the job runner's window), so blocking is short."""
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def payload_bytes(sample_or_reply) -> bytes:
    p = sample_or_reply.payload
    return p.to_bytes() if p is not None else b""


def wait_for(predicate, timeout: float, interval: float = 0.05) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` seconds pass."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())

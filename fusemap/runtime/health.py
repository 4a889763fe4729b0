"""Container health check: exit 0 when this host's instance of a service is alive on the bus.

    python -m fusemap.runtime.health SERVICE

Imports only the bus and the settings (no models, no open3d), so every service image can run it.
An instance is this host's when its id is the configured instance (``FUSEMAP_INSTANCE``, read
through :class:`fusemap.runtime.settings.ServiceSettings`) or starts with the host name (the
default id is ``hostname-pid``).
"""

from __future__ import annotations

import socket
import sys

from fusemap.runtime.bus import open_session
from fusemap.runtime.settings import ServiceSettings, SettingsError, load
from proto import keys


def alive(service: str, settings=None) -> bool:
    """Whether this host's instance of ``service`` holds its liveliness token (``settings``:
    default, the environment's :class:`~fusemap.runtime.settings.ServiceSettings`)."""
    settings = settings if settings is not None else load(ServiceSettings)
    me = settings.instance or None
    prefix = me or socket.gethostname()
    session = open_session(settings.bus())
    try:
        found = [str(r.ok.key_expr).rsplit("/", 1)[-1]
                 for r in session.liveliness().get(keys.alive_of(service), timeout=5)
                 if r.ok is not None]
    finally:
        session.close()
    # this host's: the configured id itself, else hostname-pid (the default id) of any pid
    return any(i == me if me else i.startswith(prefix + "-") for i in found)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m fusemap.runtime.health SERVICE", file=sys.stderr)
        return 2
    try:
        ok = alive(argv[0])
    except SettingsError as e:
        print(f"fusemap health: error: {e}", file=sys.stderr)
        return 2
    print("alive" if ok else "not alive")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

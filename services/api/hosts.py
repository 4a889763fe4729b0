"""Which hosts the API answers to: the ``Host`` of a request against ``FUSEMAP_API_TRUSTED_HOSTS``.

Why: DNS rebinding. With no token set, a web page the user opens can point a name it owns at
127.0.0.1, then call the API from its own origin and read (and, with no token, change) jobs and
maps: the browser still sends the page's name as ``Host``. Answering only the names we trust stops
it. A rebinding needs a name, so an IP address passes whatever the list says: no page can make a
browser send another machine's address as ``Host``, and kubelet probes and Prometheus reach a pod
by its address. ``0.0.0.0`` and ``::`` are the exception: browsers send requests for them to this
machine ("0.0.0.0 day"), so they pass only when listed.

Pure functions; ``services.api.app.TrustedHosts`` answers a refused request with the error body.
"""

from __future__ import annotations

import ipaddress
import re
from collections.abc import Sequence

from fusemap.runtime.settings import ApiSettings, env_name

VARIABLE = env_name(ApiSettings, "api_trusted_hosts")
_LABEL = r"[a-z0-9_]([a-z0-9_-]*[a-z0-9_])?"
NAME = re.compile(rf"{_LABEL}(\.{_LABEL})*\.?")
PORT = re.compile(r"[0-9]*")                         # RFC 9110: `port = *DIGIT`, empty allowed
SHOWN = 80                                           # characters of a bad header the refusal quotes


def host_of(header: str | None) -> str | None:
    """The host of a ``Host`` header, as the trusted hosts are written: lowercase, with no port,
    an IPv6 address without its brackets, a name without its final dot; None for a missing or
    malformed header."""
    value = (header or "").strip().lower()
    if value.startswith("["):                        # [IPv6]:port
        address, bracket, rest = value[1:].partition("]")
        port_ok = rest == "" or (rest.startswith(":") and PORT.fullmatch(rest[1:]))
        return address if bracket and port_ok and _address(address) is not None else None
    name, _, port = value.partition(":") if value.count(":") == 1 else (value, "", "")
    if not PORT.fullmatch(port):
        return None
    if NAME.fullmatch(name):
        return name.removesuffix(".")
    return name if _address(name) is not None else None          # a bare IPv6 address, not valid HTTP but harmless


def is_trusted(host: str, patterns: Sequence[str]) -> bool:
    """Whether the API answers ``host`` (from :func:`host_of`) under ``patterns``
    (:meth:`ApiSettings.trusted_hosts`): ``*``, the name itself, ``*.domain`` for a name under
    the domain (not the domain itself), or any IP address but the unspecified ones."""
    if "*" in patterns or host in patterns:
        return True
    address = _address(host)
    if address is not None:
        return not address.is_unspecified
    return any(p.startswith("*.") and host.endswith(p[1:]) for p in patterns)


def refusal(header: str | None) -> str:
    """The error words for a request whose ``Host`` header is not trusted: the host, and the
    setting that would let it in."""
    if header is None:
        return f"the request has no Host header: send the name the API is reached by (one of {VARIABLE})"
    host = host_of(header)
    if host is None:
        shown = header if len(header) <= SHOWN else header[:SHOWN] + "..."
        return f"the Host header {shown!r} is not a host name or address with an optional port"
    return (f"the API does not answer to the host {host!r}: add it to {VARIABLE} (comma-separated) "
            f"to reach the API by that name")


def _address(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(text)
    except ValueError:
        return None

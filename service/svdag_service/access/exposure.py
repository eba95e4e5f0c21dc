"""Whether an address the API listens on is reachable from other machines."""

from __future__ import annotations

import ipaddress


def is_loopback(host: str) -> bool:
    """``True`` for ``localhost``, ``127.0.0.0/8`` and ``::1``; any other host, a name or
    an unspecified address such as ``0.0.0.0``, counts as reachable from outside."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def refusal(host: str, keys_configured: bool, no_auth: bool) -> str | None:
    """Why ``svdag serve`` must not start on ``host``, or ``None`` when it may."""
    if keys_configured or no_auth or is_loopback(host):
        return None
    return (
        f"refusing to serve on {host} without API keys: anyone who reaches it could build "
        "and read; add a key with `svdag keys add NAME --scopes read,build` "
        "(or pass --no-auth to serve openly)"
    )

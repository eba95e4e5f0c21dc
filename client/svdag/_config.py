"""The client's defaults: the service's URL, the HTTP timeout, the connection pool, the
request headers."""

from __future__ import annotations

import httpx

from svdag._version import __version__

DEFAULT_BASE_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT = httpx.Timeout(60.0, connect=10.0)
"""HTTP timeout of one request (not of a build: see ``build(timeout=...)``)."""

TimeoutTypes = float | httpx.Timeout | None

DEFAULT_LIMITS = httpx.Limits(
    max_keepalive_connections=20, max_connections=100, keepalive_expiry=2.0
)
"""An idle pooled connection is dropped after 2 s: well before the service closes it (after
5 s idle), so that a request never goes out on a connection the server is closing (it
would fail with "Server disconnected without sending a response")."""


def default_headers(token: str | None) -> dict[str, str]:
    """``User-Agent``, and ``Authorization: Bearer <token>`` when a token is given."""
    headers = {"User-Agent": f"svdag/{__version__}"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    return headers

"""The client's defaults: the service's URL, the HTTP timeout, the request headers."""

from __future__ import annotations

import httpx

from svdag._version import __version__

DEFAULT_BASE_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT = httpx.Timeout(60.0, connect=10.0)
"""HTTP timeout of one request (not of a build: see ``build(timeout=...)``)."""

TimeoutTypes = float | httpx.Timeout | None


def default_headers(token: str | None) -> dict[str, str]:
    """``User-Agent``, and ``Authorization: Bearer <token>`` when a token is given."""
    headers = {"User-Agent": f"svdag/{__version__}"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    return headers

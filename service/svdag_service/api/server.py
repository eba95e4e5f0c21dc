"""Running the API under uvicorn with the limits a public server needs.

- at most ``SVDAG_MAX_CONNECTIONS`` connections and requests at once per process
  (uvicorn answers 503 above it);
- a connection must send a request's headers within ``SVDAG_HEADER_TIMEOUT_SECONDS``
  of opening (or of its previous answer), else it is closed: a client that trickles
  its headers, or connects and sends nothing, cannot hold a descriptor forever;
- idle keep-alive connections close after 5 s; headers are at most 64 KiB.

Upload bodies have limits of their own (:mod:`svdag_service.api.upload`).
"""

from __future__ import annotations

import asyncio
import functools
import logging
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from svdag_service.settings import Settings

log = logging.getLogger("svdag.api")

KEEP_ALIVE_SECONDS = 5
MAX_HEADER_BYTES = 64 * 1024


class HeaderTimeoutProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol, closing connections whose headers do not arrive in
    ``header_timeout`` seconds."""

    def __init__(self, *args: Any, header_timeout: float, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.header_timeout = header_timeout
        self._header_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def on_headers_complete(self) -> None:
        self._disarm()
        super().on_headers_complete()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing() and not self.pipeline:
            self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def _arm(self) -> None:
        self._disarm()
        self._header_timer = self.loop.call_later(self.header_timeout, self._expire)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _expire(self) -> None:
        self._header_timer = None
        if not self.transport.is_closing():
            log.info("closed a connection from %s: no request headers in %g s", self.client,
                     self.header_timeout)  # fmt: skip
            self.transport.close()


def uvicorn_options(settings: Settings) -> dict[str, Any]:
    """The keyword arguments of ``uvicorn.run`` that bound what a connection may hold."""
    return {
        "http": functools.partial(
            HeaderTimeoutProtocol, header_timeout=settings.header_timeout_seconds
        ),
        "limit_concurrency": settings.max_connections,
        "timeout_keep_alive": KEEP_ALIVE_SECONDS,
        "h11_max_incomplete_event_size": MAX_HEADER_BYTES,
        "log_level": settings.log_level,
        "access_log": False,
    }

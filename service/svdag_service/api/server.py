"""Running the API under uvicorn with the limits a public server needs.

- at most ``SVDAG_MAX_CONNECTIONS`` connections and requests at once per process
  (a request above it gets 503 problem+json, ``Retry-After: 1``, and its connection is
  closed);
- a connection must send a request's headers within ``SVDAG_HEADER_TIMEOUT_SECONDS``
  of opening (or of its previous answer), else it is closed: a client that trickles
  its headers, or connects and sends nothing, cannot hold a descriptor forever;
- idle keep-alive connections close after 5 s; headers are at most 64 KiB (431 above);
- a request that is not HTTP/1.1 (a malformed request line, ``Content-Length``, ...) is
  answered 400 in ``application/problem+json``, as every other error.

Upload bodies have limits of their own (:mod:`svdag_service.api.upload`).
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
from http import HTTPStatus
from typing import Any

import httptools
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from svdag_service.settings import Settings

log = logging.getLogger("svdag.api")

KEEP_ALIVE_SECONDS = 5
MAX_HEADER_BYTES = 64 * 1024


class HeaderTimeoutProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol, closing connections whose headers do not arrive in
    ``header_timeout`` seconds."""

    def __init__(
        self, *args: Any, header_timeout: float, connection_limit: int, **kwargs: Any
    ) -> None:
        super().__init__(*args, **kwargs)
        self.header_timeout = header_timeout
        self.connection_limit = connection_limit
        self._header_timer: asyncio.TimerHandle | None = None
        self._header_bytes = 0  # received while the timer waits for a request's headers
        self._head_bytes = 0  # of the request line and headers parsed so far
        self._head_too_large = False

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def data_received(self, data: bytes) -> None:
        waiting = self._header_timer is not None
        if waiting:
            self._header_bytes += len(data)
        super().data_received(data)
        # httptools has no limit of its own: headers still incomplete past it are refused.
        if waiting and self._header_timer is not None and self._header_bytes > MAX_HEADER_BYTES:
            self._disarm()
            self._send_problem(431, f"the request's headers exceed {MAX_HEADER_BYTES} bytes")

    def on_message_begin(self) -> None:
        self._head_bytes = 0
        super().on_message_begin()

    def on_url(self, url: bytes) -> None:
        self._count_head(len(url))
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._count_head(len(name) + len(value) + 4)
        super().on_header(name, value)

    def _count_head(self, size: int) -> None:
        """Stop the parser (``send_400_response`` answers 431) past MAX_HEADER_BYTES."""
        self._head_bytes += size
        if self._head_bytes > MAX_HEADER_BYTES:
            self._head_too_large = True
            raise httptools.HttpParserError("headers too large")

    def send_400_response(self, msg: str) -> None:
        if self._head_too_large:
            self._send_problem(431, f"the request's headers exceed {MAX_HEADER_BYTES} bytes")
            return
        self._send_problem(
            400, "the request is not valid HTTP/1.1 (its request line or a header such as "
            "Content-Length is malformed)",
        )  # fmt: skip

    def _send_problem(self, status: int, detail: str) -> None:
        """Answer ``status`` as problem+json outside any request cycle, and close."""
        if self.transport.is_closing():
            return
        phrase = HTTPStatus(status).phrase
        body = json.dumps(
            {"type": "about:blank", "title": phrase, "status": status, "detail": detail}
        ).encode()
        head = (
            f"HTTP/1.1 {status} {phrase}\r\ncontent-type: application/problem+json\r\n"
            f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
        )
        self.transport.write(head.encode("ascii") + body)
        self.transport.close()

    def on_headers_complete(self) -> None:
        self._disarm()
        if (
            len(self.connections) <= self.connection_limit
            and len(self.tasks) < self.connection_limit
        ):
            super().on_headers_complete()
            return
        # Over the limit: this request gets the 503 below (uvicorn's own is text/plain).
        app, self.app = self.app, _overloaded
        try:
            super().on_headers_complete()
        finally:
            self.app = app

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing() and not self.pipeline:
            self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def _arm(self) -> None:
        self._disarm()
        self._header_bytes = 0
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


async def _overloaded(scope: Any, receive: Any, send: Any) -> None:
    """The answer to a request over ``SVDAG_MAX_CONNECTIONS``: 503 problem+json."""
    body = json.dumps(
        {
            "type": "about:blank",
            "title": "Service Unavailable",
            "status": 503,
            "detail": "the server has as many connections as it serves at once "
            "(SVDAG_MAX_CONNECTIONS); retry shortly",
        }
    ).encode()
    headers = [
        (b"content-type", b"application/problem+json"),
        (b"content-length", str(len(body)).encode()),
        (b"retry-after", b"1"),
        (b"connection", b"close"),
    ]
    await send({"type": "http.response.start", "status": 503, "headers": headers})
    await send({"type": "http.response.body", "body": body, "more_body": False})


def uvicorn_options(settings: Settings) -> dict[str, Any]:
    """The keyword arguments of ``uvicorn.run`` that bound what a connection may hold."""
    return {
        "http": functools.partial(
            HeaderTimeoutProtocol,
            header_timeout=settings.header_timeout_seconds,
            connection_limit=settings.max_connections,
        ),
        "timeout_keep_alive": KEEP_ALIVE_SECONDS,
        "h11_max_incomplete_event_size": MAX_HEADER_BYTES,
        "log_level": settings.log_level,
        "access_log": False,
    }

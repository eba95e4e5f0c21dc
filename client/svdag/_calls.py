"""What a flow yields to the client running it: a :class:`Call` (send this request,
give me the answer) or a :class:`Sleep`; :data:`Flow` is such a generator."""

from __future__ import annotations

from collections.abc import Generator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TypeVar

import httpx

T = TypeVar("T")
Flow = Generator["Call | Sleep", "httpx.Response | None", T]


@dataclass(frozen=True)
class Call:
    """One request a flow wants sent; the path is relative to the client's base URL."""

    method: str
    path: str
    params: Mapping[str, str | int] | None = None
    headers: Mapping[str, str] | None = None
    files: Mapping[str, tuple[str, bytes | IO[bytes], str]] | None = None
    data: Mapping[str, str] | None = None
    content: bytes | None = None
    """A raw request body (give its ``Content-Type`` in ``headers``)."""
    progress: str | None = None
    """Show a progress bar with this label while the body downloads."""
    sink: Path | None = None
    """Write a 200 answer's body to this file as it arrives, not to memory."""

    @property
    def streamed(self) -> bool:
        """Whether the answer's body is read in chunks (for a progress bar or a sink)."""
        return self.progress is not None or self.sink is not None

    def build_request(self, http: httpx.Client | httpx.AsyncClient) -> httpx.Request:
        """The :class:`httpx.Request` of this call on ``http``."""
        return http.build_request(
            self.method,
            self.path,
            params=self.params,
            headers=self.headers,
            files=self.files,
            data=self.data,
            content=self.content,
        )


@dataclass(frozen=True)
class Sleep:
    """A pause a flow wants, in seconds."""

    seconds: float


def request(call: Call) -> Flow[httpx.Response]:
    """The flow of one request: its answer."""
    response = yield call
    assert response is not None
    return response

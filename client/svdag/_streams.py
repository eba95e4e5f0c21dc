"""Streamed answers: where a body's chunks go while it downloads, and the answer made of them.

A :class:`~svdag._flows.Call` with a progress label or a sink is sent streamed; each
client reads the chunks (blocking or awaiting) and hands them to these helpers.
"""

from __future__ import annotations

from pathlib import Path
from typing import IO

import httpx


class Sink:
    """Where a streamed body goes: a file (``write`` is True), or nowhere (False: the
    caller keeps the chunks)."""

    def __init__(self, path: Path | None) -> None:
        self._file: IO[bytes] | None = open(path, "wb") if path is not None else None  # noqa: SIM115

    def write(self, chunk: bytes) -> bool:
        """Write ``chunk`` to the file; False when there is none."""
        if self._file is None:
            return False
        self._file.write(chunk)
        return True

    def __enter__(self) -> Sink:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._file is not None:
            self._file.close()


def streamed(response: httpx.Response, chunks: list[bytes]) -> httpx.Response:
    """A read response from the raw chunks of a streamed one."""
    return httpx.Response(
        response.status_code,
        headers=response.headers,
        content=b"".join(chunks),
        request=response.request,
        extensions=response.extensions,
    )

"""Request bodies read with time limits: a body that stalls or drags on is dropped."""

from __future__ import annotations

import time
from collections.abc import AsyncIterator

import anyio
from starlette.requests import Request

from svdag_service.api.problems import Problem


async def timed_chunks(
    request: Request, idle_seconds: float, total_seconds: float
) -> AsyncIterator[bytes]:
    """The body's chunks as they arrive.

    Raises:
        Problem: 408 when no byte came for ``idle_seconds`` (``SVDAG_BODY_IDLE_SECONDS``)
            or the whole body took longer than ``total_seconds``
            (``SVDAG_BODY_MAX_SECONDS``); the connection is closed after the answer.
    """
    deadline = time.monotonic() + total_seconds
    stream = request.stream().__aiter__()
    while True:
        left = deadline - time.monotonic()
        wait = min(idle_seconds, left)
        chunk: bytes | None = None
        with anyio.move_on_after(max(wait, 0.0)):
            try:
                chunk = await stream.__anext__()
            except StopAsyncIteration:
                return
        if chunk is None:
            slow = left <= idle_seconds
            raise Problem(
                408,
                f"the request body took longer than {total_seconds:g} s (SVDAG_BODY_MAX_SECONDS)"
                if slow
                else f"the request body sent nothing for {idle_seconds:g} s "
                "(SVDAG_BODY_IDLE_SECONDS); the upload was dropped",
                headers={"Connection": "close"},
            )
        yield chunk

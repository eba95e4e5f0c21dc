"""The awaitable client of the svdag service, :class:`AsyncClient`: it runs the flows of
:mod:`svdag._flows` with awaitable I/O."""

from __future__ import annotations

import asyncio
import builtins
import os
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, TypeVar, overload

import httpx
import numpy as np
from numpy.typing import ArrayLike, NDArray

from svdag._bodies import BuildChoices, MeshInput, render_params
from svdag._calls import Call, Flow, Sleep
from svdag._config import (
    DEFAULT_BASE_URL,
    DEFAULT_LIMITS,
    DEFAULT_TIMEOUT,
    TimeoutTypes,
    default_headers,
)
from svdag._errors import transport_error
from svdag._flows import Flows
from svdag._jobs import AsyncJob
from svdag._progress import download_bar
from svdag._streams import Sink, streamed
from svdag.dag import DAG

T = TypeVar("T")


class AsyncClient:
    """The awaitable twin of :class:`Client`: the same arguments and methods.

    Args:
        transport: an :class:`httpx.AsyncBaseTransport` (``httpx.ASGITransport(app)``
            talks to an ASGI app in process).

    Use it as an async context manager, or await :meth:`aclose`.
    """

    def __init__(
        self,
        base_url: str = DEFAULT_BASE_URL,
        *,
        timeout: TimeoutTypes = DEFAULT_TIMEOUT,
        token: str | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        cache_dir: str | os.PathLike[str] | Literal[False] | None = None,
    ) -> None:
        self._flows = Flows(base_url, cache_dir)
        self._http = httpx.AsyncClient(
            base_url=self._flows.base_url,
            timeout=timeout,
            headers=default_headers(token),
            transport=transport,
            limits=DEFAULT_LIMITS,
        )

    @property
    def base_url(self) -> str:
        return self._flows.base_url

    async def _run(self, flow: Flow[T]) -> T:
        try:
            step = next(flow)
            while True:
                if isinstance(step, Sleep):
                    await asyncio.sleep(step.seconds)
                    step = flow.send(None)
                    continue
                try:
                    response = await self._send(step)
                except httpx.HTTPError as exc:
                    step = flow.throw(transport_error(exc, step))
                else:
                    step = flow.send(response)
        except StopIteration as stop:
            result: T = stop.value
            return result
        finally:
            flow.close()

    async def _send(self, call: Call) -> httpx.Response:
        request = call.build_request(self._http)
        response = await self._http.send(request, stream=call.streamed)
        if not call.streamed:
            return response
        try:
            if response.status_code != 200:
                await response.aread()
                return response
            chunks: list[bytes] = []
            with download_bar(call.progress, response) as bar, Sink(call.sink) as sink:
                async for chunk in response.aiter_raw():
                    if not sink.write(chunk):
                        chunks.append(chunk)
                    bar.update(len(chunk))
            return streamed(response, chunks)
        finally:
            await response.aclose()

    @overload
    async def build(
        self,
        mesh: MeshInput,
        depth: int = ...,
        bounds: Sequence[float] | None = ...,
        *,
        wait: Literal[True] = ...,
        timeout: float | None = ...,
        progress: bool = ...,
        colors: bool = ...,
        color_error: int = ...,
        encoding: str = ...,
    ) -> DAG: ...

    @overload
    async def build(
        self,
        mesh: MeshInput,
        depth: int = ...,
        bounds: Sequence[float] | None = ...,
        *,
        wait: Literal[False],
        timeout: float | None = ...,
        progress: bool = ...,
        colors: bool = ...,
        color_error: int = ...,
        encoding: str = ...,
    ) -> AsyncJob: ...

    async def build(
        self,
        mesh: MeshInput,
        depth: int = 10,
        bounds: Sequence[float] | None = None,
        *,
        wait: bool = True,
        timeout: float | None = None,
        progress: bool = False,
        colors: bool = False,
        color_error: int = 0,
        encoding: str = "svdag",
    ) -> DAG | AsyncJob:
        """Upload a mesh and build its DAG (see :meth:`Client.build`)."""
        choices = BuildChoices(
            depth, bounds, colors=colors, color_error=color_error, encoding=encoding
        )
        if wait:
            return await self._run(self._flows.build(mesh, choices, timeout, progress))
        return AsyncJob(self, await self._run(self._flows.submit(mesh, choices)))

    async def job(self, job_id: str) -> AsyncJob:
        """The build job ``job_id`` as the server sees it now."""
        return AsyncJob(self, await self._run(self._flows.job(job_id)))

    async def cancel(self, job_id: str) -> AsyncJob:
        """Cancel a queued or running build job (see :meth:`Client.cancel`)."""
        return AsyncJob(self, await self._run(self._flows.cancel(job_id)))

    async def delete(self, dag_id: str) -> None:
        """Remove a stored DAG and its cached copy (see :meth:`Client.delete`)."""
        await self._run(self._flows.delete(dag_id))

    async def dag(self, dag_id: str, *, progress: bool = False) -> DAG:
        """Download the DAG ``dag_id`` (see :meth:`Client.dag`)."""
        return await self._run(self._flows.dag(dag_id, progress))

    async def download(
        self, dag_id: str, path: str | os.PathLike[str], *, progress: bool = False
    ) -> Path:
        """Save the DAG file ``dag_id`` at ``path``, streamed (see :meth:`Client.download`)."""
        return await self._run(self._flows.download(dag_id, Path(path), progress))

    async def stats(self, dag_id: str) -> dict[str, Any]:
        """The DAG's statistics (see :meth:`Client.stats`)."""
        return await self._run(self._flows.stats(dag_id))

    async def raycast(
        self, dag_id: str, origins: ArrayLike, directions: ArrayLike
    ) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
        """Trace rays through the DAG on the server (see :meth:`Client.raycast`)."""
        return await self._run(self._flows.raycast(dag_id, origins, directions))

    async def render(
        self,
        dag_id: str,
        *,
        width: int | None = None,
        height: int | None = None,
        azimuth: float | None = None,
        elevation: float | None = None,
        fov: float | None = None,
        shadows: bool | None = None,
        ao: int | None = None,
        samples: int | None = None,
        framing: Literal["box", "grid"] | None = None,
    ) -> bytes:
        """A PNG of the DAG rendered by the server (see :meth:`Client.render`)."""
        params = render_params(
            width, height, azimuth, elevation, fov, shadows, ao, samples, framing
        )
        return await self._run(self._flows.render(dag_id, params))

    async def aclose(self) -> None:
        """Close the connections."""
        await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    async def list(self, limit: int | None = None) -> builtins.list[dict[str, Any]]:
        """The stored DAGs, newest first (see :meth:`Client.list`)."""
        return await self._run(self._flows.list(limit))

"""The blocking client of the svdag service, :class:`Client`: it runs the flows of
:mod:`svdag._flows` with blocking I/O."""

from __future__ import annotations

import builtins
import os
import time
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
from svdag._jobs import Job
from svdag._progress import download_bar
from svdag._streams import Sink, streamed
from svdag.dag import DAG

T = TypeVar("T")


class Client:
    """A blocking client of the svdag service.

    Args:
        base_url: the service's URL.
        timeout: HTTP timeout of each request, in seconds (or an :class:`httpx.Timeout`).
        token: sent as ``Authorization: Bearer <token>``.
        transport: an :class:`httpx.BaseTransport` to send requests with (default: HTTP).
        cache_dir: where downloaded DAGs are cached by ETag (default: the user cache
            directory, ``platformdirs.user_cache_path("svdag") / "dags"``); ``False``
            for no cache.

    Use it as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        base_url: str = DEFAULT_BASE_URL,
        *,
        timeout: TimeoutTypes = DEFAULT_TIMEOUT,
        token: str | None = None,
        transport: httpx.BaseTransport | None = None,
        cache_dir: str | os.PathLike[str] | Literal[False] | None = None,
    ) -> None:
        self._flows = Flows(base_url, cache_dir)
        self._http = httpx.Client(
            base_url=self._flows.base_url,
            timeout=timeout,
            headers=default_headers(token),
            transport=transport,
            limits=DEFAULT_LIMITS,
        )

    @property
    def base_url(self) -> str:
        return self._flows.base_url

    def _run(self, flow: Flow[T]) -> T:
        try:
            step = next(flow)
            while True:
                if isinstance(step, Sleep):
                    time.sleep(step.seconds)
                    step = flow.send(None)
                    continue
                try:
                    response = self._send(step)
                except httpx.HTTPError as exc:
                    step = flow.throw(transport_error(exc, step))
                else:
                    step = flow.send(response)
        except StopIteration as stop:
            result: T = stop.value
            return result
        finally:
            flow.close()

    def _send(self, call: Call) -> httpx.Response:
        request = call.build_request(self._http)
        response = self._http.send(request, stream=call.streamed)
        if not call.streamed:
            return response
        try:
            if response.status_code != 200:
                response.read()
                return response
            chunks: list[bytes] = []
            with download_bar(call.progress, response) as bar, Sink(call.sink) as sink:
                for chunk in response.iter_raw():
                    if not sink.write(chunk):
                        chunks.append(chunk)
                    bar.update(len(chunk))
            return streamed(response, chunks)
        finally:
            response.close()

    @overload
    def build(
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
    def build(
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
    ) -> Job: ...

    def build(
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
    ) -> DAG | Job:
        """Upload a mesh and build its DAG.

        Args:
            mesh: a path, the file's bytes, a binary file object, or a
                ``trimesh.Trimesh`` (sent as PLY). The server tells the type by the
                file name's extension, else by the bytes.
            depth: the grid is ``2^depth`` voxels on a side.
            bounds: ``(x, y, z, side)``: the grid cube's min corner and side in mesh
                units; default: fitted to the mesh by the server.
            wait: wait for the build and return its DAG; ``False``: return the :class:`Job`.
            timeout: with ``wait``, seconds to wait for the build (``None``: no limit).
            progress: with ``wait``, show a progress bar (tqdm, on stderr).
            colors: keep the mesh's colours (its textures, vertex and material colours):
                the DAG then has :attr:`DAG.has_colors`.
            color_error: with ``colors``, every channel of every stored colour is within
                this of the sampled 8-bit colour (0..255; 0: lossless).
            encoding: ``"svdag"``, the plain DAG, or ``"ssvdag"``, the DAG minimal under
                the 8 mirrors (about half the bytes; :class:`DAG` reads both alike).

        Raises:
            BuildFailed: the build failed (``detail`` is the job's message).
            BuildTimeout: the build did not end within ``timeout`` (it keeps running on the server).
            APIError: the server refused the upload (bad depth, bounds or mesh: 422).
        """
        choices = BuildChoices(
            depth, bounds, colors=colors, color_error=color_error, encoding=encoding
        )
        if wait:
            return self._run(self._flows.build(mesh, choices, timeout, progress))
        return Job(self, self._run(self._flows.submit(mesh, choices)))

    def job(self, job_id: str) -> Job:
        """The build job ``job_id`` as the server sees it now."""
        return Job(self, self._run(self._flows.job(job_id)))

    def cancel(self, job_id: str) -> Job:
        """Cancel the queued or running build job ``job_id`` (``DELETE /jobs/{id}``): a
        running build stops within about a second; the job ends ``cancelled``.

        Raises:
            NotFound: no such job. APIError: 409 it has ended already; 403 the key does
            not own it.
        """
        return Job(self, self._run(self._flows.cancel(job_id)))

    def delete(self, dag_id: str) -> None:
        """Remove the stored DAG ``dag_id`` (``DELETE /dag/{id}``) and its cached copy.

        With API keys, an owner gives up their ownership (the DAG goes with its last
        owner) and an admin removes it.

        Raises:
            NotFound: no such DAG. APIError: 409 it is being served right now (retry);
            403 the key does not own it.
        """
        self._run(self._flows.delete(dag_id))

    def dag(self, dag_id: str, *, progress: bool = False) -> DAG:
        """Download the DAG ``dag_id`` (a 304 on the cached ETag reads the cached file).

        Args:
            dag_id: the build id.
            progress: show a download progress bar (tqdm, on stderr).

        Raises:
            NotFound: no such DAG. BuildFailed: its build failed.
            APIError: 409 while it is not built yet.
        """
        return self._run(self._flows.dag(dag_id, progress))

    def download(
        self, dag_id: str, path: str | os.PathLike[str], *, progress: bool = False
    ) -> Path:
        """Save the DAG file ``dag_id`` at ``path`` without holding it in memory.

        The body is streamed to a file beside ``path``, checked (magic, header, crc)
        and renamed over ``path``; for DAGs too large to load, or to keep as files.

        Raises:
            NotFound: no such DAG. BuildFailed: its build failed. APIError: 409 while it
            is not built yet. FormatError: the file that came is malformed.
        """
        return self._run(self._flows.download(dag_id, Path(path), progress))

    def stats(self, dag_id: str) -> dict[str, Any]:
        """The DAG's statistics: ``{"id", "size", "etag", "options", "stats", ...times}``."""
        return self._run(self._flows.stats(dag_id))

    def raycast(
        self, dag_id: str, origins: ArrayLike, directions: ArrayLike
    ) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
        """Trace rays through the DAG on the server (its OpenCL tracer).

        Args:
            dag_id: the build id.
            origins: (n, 3) ray origins, mesh coordinates (sent as float32).
            directions: (n, 3) ray directions, mesh units per unit of ``t`` (need not be
                unit length; a zero direction is a miss). The two broadcast against
                each other (e.g. one origin, many directions).

        Returns:
            t: (n,) float32, the first hit is ``origin + t * direction``; ``inf`` for a miss.
            voxel: (n, 3) int32, ``(i, j, k)`` of the hit voxel; ``-1`` for a miss.

        Raises:
            NotFound: no such DAG. BuildFailed: its build failed. APIError: 409 not
            built yet; 413 more rays than the server takes at once; 422 bad rays.
        """
        return self._run(self._flows.raycast(dag_id, origins, directions))

    def render(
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
        """A PNG of the DAG rendered by the server's tracer (``None``: the server's default).

        Args:
            dag_id: the build id.
            width, height: pixels, 1..4096 (default 640 x 480).
            azimuth: degrees about the vertical axis, the camera orbiting the grid's centre.
            elevation: degrees above the horizon, -90..90.
            fov: vertical field of view, degrees, 0..180 exclusive.
            shadows: hard shadows of the directional light.
            ao: ambient-occlusion rays per pixel (0: none).
            samples: anti-aliasing samples per pixel (the server's default: 4 up to
                1920 x 1080 pixels, else 1; at most its ``SVDAG_RENDER_MAX_SAMPLES``).
            framing: ``"box"`` (default) aims the camera at the set voxels' box,
                ``"grid"`` at the whole grid.

        Returns:
            The PNG file's bytes.

        Raises:
            NotFound: no such DAG. BuildFailed: its build failed. APIError: 409 not
            built yet; 422 bad parameters.
        """
        params = render_params(
            width, height, azimuth, elevation, fov, shadows, ao, samples, framing
        )
        return self._run(self._flows.render(dag_id, params))

    def close(self) -> None:
        """Close the connections."""
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def list(self, limit: int | None = None) -> builtins.list[dict[str, Any]]:
        """The stored DAGs, newest first (all of them, or the first ``limit``).

        Each item: ``{"id", "size", "etag", "options", "filename", "created_at",
        "finished_at", "links"}``.
        """
        return self._run(self._flows.list(limit))

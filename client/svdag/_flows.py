"""What both clients do, written once, sans I/O, as *flows*.

A flow is a generator that yields :class:`Call` (send this request) or
:class:`Sleep` (wait this long) and gets the :class:`httpx.Response` back (``None``
after a sleep); its return value is the call's result. :class:`~svdag.Client` runs
flows with blocking I/O, :class:`~svdag.AsyncClient` with awaitable I/O. The flows
cover the requests, how answers and errors are read, polling with back-off and the
ETag cache of downloaded DAGs; an endpoint is added by writing its flow here and a
one-line method in each client.
"""

from __future__ import annotations

import builtins
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal
from urllib.parse import quote

import numpy as np
from numpy.typing import ArrayLike, NDArray

from svdag._bodies import (
    BuildChoices,
    MeshInput,
    check_file,
    hits_of,
    mesh_part,
    rays_npy,
)
from svdag._cache import DagCache, default_cache_dir
from svdag._calls import Call, Flow, Sleep, T, request
from svdag._errors import (
    build_failed,
    build_failed_answer,
    json_object,
    raise_for_dag_status,
    raise_for_status,
)
from svdag._progress import build_bar, show
from svdag.dag import DAG
from svdag.exceptions import APIError, BuildCancelled, BuildTimeout, FormatError

POLL_FIRST = 0.1
"""Seconds before the first poll of a job; each pause is POLL_FACTOR longer, up to POLL_MAX."""
POLL_FACTOR = 1.5
POLL_MAX = 2.0
PAGE_SIZE = 200
"""DAGs asked for per page of ``GET /dags``."""
NPY_TYPE = "application/x-npy"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class Flows:
    """The flows of the service's endpoints, for one base URL and DAG cache."""

    def __init__(
        self, base_url: str, cache_dir: str | os.PathLike[str] | Literal[False] | None
    ) -> None:
        self.base_url = str(base_url).rstrip("/")
        if cache_dir is False:
            self.cache: DagCache | None = None
        else:
            self.cache = DagCache(Path(cache_dir) if cache_dir else default_cache_dir())

    @staticmethod
    def _id_path(prefix: str, job_id: str, suffix: str = "") -> str:
        if not isinstance(job_id, str) or not job_id:
            raise ValueError(f"a job or DAG id must be a non-empty string, not {job_id!r}")
        return f"{prefix}/{quote(job_id, safe='')}{suffix}"

    def submit(self, mesh: MeshInput, choices: BuildChoices) -> Flow[dict[str, Any]]:
        """Upload a mesh (``POST /build``); the new job object."""
        form = choices.form()
        part = mesh_part(mesh)
        response = yield from request(Call("POST", "/build", files={"mesh": part}, data=form))
        body = json_object(response)
        if "id" not in body:
            raise APIError(response.status_code, "Unexpected answer", "POST /build gave no id")
        return body

    def job(self, job_id: str) -> Flow[dict[str, Any]]:
        """The job object of ``GET /jobs/{id}``."""
        response = yield from request(Call("GET", self._id_path("/jobs", job_id)))
        return json_object(response)

    def cancel(self, job_id: str) -> Flow[dict[str, Any]]:
        """Cancel a queued or running job (``DELETE /jobs/{id}``); the job object."""
        response = yield from request(Call("DELETE", self._id_path("/jobs", job_id)))
        return json_object(response)

    def delete(self, dag_id: str) -> Flow[None]:
        """Remove a stored DAG (``DELETE /dag/{id}``); the cached copy goes too."""
        response = yield from request(Call("DELETE", self._id_path("/dag", dag_id)))
        raise_for_status(response)
        if self.cache is not None:
            self.cache.drop(self.cache.path(self.base_url, dag_id))

    def wait(
        self,
        body: dict[str, Any],
        timeout: float | None,
        progress: bool,
        observe: Callable[[dict[str, Any]], None] | None = None,
    ) -> Flow[dict[str, Any]]:
        """Poll the job until it ends; the last job object.

        Raises :class:`BuildFailed` when it failed, :class:`BuildTimeout` when it has not
        ended ``timeout`` seconds after the start.

        ``observe`` is called with every job object read, the first one included.
        """
        job_id = str(body["id"])
        deadline = None if timeout is None else time.monotonic() + timeout
        delay = POLL_FIRST
        bar = build_bar(job_id) if progress else None
        try:
            while True:
                if observe is not None:
                    observe(body)
                if bar is not None:
                    show(bar, body)
                status = body.get("status")
                if status == "done":
                    return body
                if status == "failed":
                    raise build_failed(body)
                if status == "cancelled":
                    raise BuildCancelled(f"job {job_id} was cancelled before it ended")
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    raise BuildTimeout(
                        f"job {job_id} is still {status} ({float(body.get('progress') or 0):.0%}"
                        f", {body.get('stage')}) after {timeout:g} s"
                    )
                pause = delay if deadline is None else min(delay, deadline - now)
                yield Sleep(pause)
                delay = min(delay * POLL_FACTOR, POLL_MAX)
                body = yield from self.job(job_id)
        finally:
            if bar is not None:
                bar.close()

    def wait_then(
        self,
        body: dict[str, Any],
        timeout: float | None,
        progress: bool,
        observe: Callable[[dict[str, Any]], None],
        then: Flow[T],
    ) -> Flow[T]:
        """:meth:`wait` for the job, then the flow ``then`` (not started before)."""
        yield from self.wait(body, timeout, progress, observe)
        return (yield from then)

    def dag(self, dag_id: str, progress: bool = False) -> Flow[DAG]:
        """Download a DAG, sending the cached ETag; a 304 reads the cached file."""
        path = self._id_path("/dag", dag_id)
        label = f"{dag_id[:12]} download" if progress else None
        entry_path = self.cache.path(self.base_url, dag_id) if self.cache else None
        entry = self.cache.read(entry_path) if self.cache and entry_path else None
        headers = {"If-None-Match": entry[0]} if entry else None
        response = yield from request(Call("GET", path, headers=headers, progress=label))
        if response.status_code == 304 and entry is not None:
            try:
                return DAG(entry[1])
            except FormatError:
                assert self.cache is not None
                assert entry_path is not None
                self.cache.drop(entry_path)
                response = yield from request(Call("GET", path, progress=label))
        raise_for_dag_status(response, path)
        data = response.content
        try:
            dag = DAG(data)
        except FormatError as exc:
            raise FormatError(
                f"the server sent a malformed .svdag file for {dag_id}: {exc}"
            ) from exc
        etag = response.headers.get("etag")
        if self.cache is not None and entry_path is not None and etag:
            self.cache.write(entry_path, etag, data)
        return dag

    def download(self, dag_id: str, target: Path, progress: bool = False) -> Flow[Path]:
        """Save a DAG's file at ``target``, streamed to disk (never whole in memory) and
        checked (magic, header, crc) before it replaces ``target``."""
        path = self._id_path("/dag", dag_id)
        label = f"{dag_id[:12]} download" if progress else None
        part = target.with_name(f".{target.name}.part")
        try:
            response = yield from request(Call("GET", path, progress=label, sink=part))
            raise_for_dag_status(response, path)
            check_file(part, dag_id)
            os.replace(part, target)
        finally:
            part.unlink(missing_ok=True)
        return target

    def build(
        self, mesh: MeshInput, choices: BuildChoices, timeout: float | None, progress: bool
    ) -> Flow[DAG]:
        """Upload, wait for the build, download its DAG."""
        body = yield from self.submit(mesh, choices)
        body = yield from self.wait(body, timeout, progress)
        return (yield from self.dag(str(body["id"]), progress))

    def stats(self, dag_id: str) -> Flow[dict[str, Any]]:
        """The object of ``GET /dag/{id}/stats``."""
        response = yield from request(Call("GET", self._id_path("/dag", dag_id, "/stats")))
        return json_object(response, build_failed_on_422=True)

    def raycast(
        self, dag_id: str, origins: ArrayLike, directions: ArrayLike
    ) -> Flow[tuple[NDArray[np.float32], NDArray[np.int32]]]:
        """Trace rays on the server (``POST /dag/{id}/rays`` with an ``.npy`` body)."""
        path = self._id_path("/dag", dag_id, "/rays")
        body = rays_npy(origins, directions)
        headers = {"Content-Type": NPY_TYPE, "Accept": NPY_TYPE}
        response = yield from request(Call("POST", path, headers=headers, content=body))
        raise_for_status(response, build_failed_on_422=build_failed_answer(response))
        return hits_of(response, path)

    def render(self, dag_id: str, params: Mapping[str, str | int]) -> Flow[bytes]:
        """A PNG of a DAG (``GET /dag/{id}/render.png``)."""
        path = self._id_path("/dag", dag_id, "/render.png")
        response = yield from request(Call("GET", path, params=params))
        raise_for_status(response, build_failed_on_422=build_failed_answer(response))
        data = response.content
        if response.status_code != 200 or not data.startswith(PNG_SIGNATURE):
            raise APIError(
                response.status_code,
                "Unexpected answer",
                f"GET {path} answered {response.status_code} without a PNG",
            )
        return data

    def list(self, limit: int | None) -> Flow[builtins.list[dict[str, Any]]]:
        """Every stored DAG (up to ``limit``), newest first, following the pages."""
        items: builtins.list[dict[str, Any]] = []
        cursor: str | None = None
        while limit is None or len(items) < limit:
            page = PAGE_SIZE if limit is None else max(1, min(PAGE_SIZE, limit - len(items)))
            params: dict[str, str | int] = {"limit": page}
            if cursor is not None:
                params["cursor"] = cursor
            response = yield from request(Call("GET", "/dags", params=params))
            body = json_object(response)
            batch = body.get("items")
            if not isinstance(batch, builtins.list):
                raise APIError(response.status_code, "Unexpected answer", "GET /dags gave no items")
            items.extend(item for item in batch if isinstance(item, dict))
            cursor = body.get("next_cursor")
            if not cursor or not batch:
                break
        return items if limit is None else items[:limit]

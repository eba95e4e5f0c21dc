"""The HTTP client of the svdag service: :class:`Client` and :class:`AsyncClient`.

Both have the same methods; :class:`AsyncClient`'s are awaitable. What a call does
(the requests, how answers and errors are read, polling with back-off, the ETag
cache of downloaded DAGs) is written once, as a *flow*: a generator that yields
:class:`_Call` (send this request) or :class:`_Sleep` (wait this long) and gets the
:class:`httpx.Response` back. Each client only runs flows, with blocking or
awaitable I/O. An endpoint is added by writing its flow and two one-line methods.

Errors (:mod:`svdag.exceptions`): :class:`~svdag.TransportError` (no connection,
broken connection) and its :class:`~svdag.Timeout`; :class:`~svdag.APIError` for an
error answer (its problem+json fields), :class:`~svdag.NotFound` for 404 and
:class:`~svdag.BuildFailed` for a build that failed.
"""

from __future__ import annotations

import asyncio
import builtins
import contextlib
import hashlib
import io
import operator
import os
import sys
import tempfile
import time
from collections.abc import Callable, Generator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any, Literal, TypeVar, overload
from urllib.parse import quote

import httpx
import numpy as np
from numpy.typing import ArrayLike, NDArray

import svdag.format as fmt
from svdag._version import __version__
from svdag.dag import DAG
from svdag.exceptions import (
    APIError,
    BuildFailed,
    FormatError,
    NotFound,
    Timeout,
    TransportError,
)

if TYPE_CHECKING:
    from tqdm import tqdm

__all__ = ["DEFAULT_BASE_URL", "AsyncClient", "AsyncJob", "Client", "Job", "MeshInput"]

DEFAULT_BASE_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT = httpx.Timeout(60.0, connect=10.0)
"""HTTP timeout of one request (not of a build: see ``build(timeout=...)``)."""

POLL_FIRST = 0.1
POLL_FACTOR = 1.5
POLL_MAX = 2.0
PAGE_SIZE = 200
NPY_TYPE = "application/x-npy"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

MeshInput = str | os.PathLike[str] | bytes | bytearray | memoryview | IO[bytes] | Any
"""A path, the file's bytes, a binary file object, or a ``trimesh.Trimesh``."""
TimeoutTypes = float | httpx.Timeout | None

T = TypeVar("T")
_Flow = Generator["_Call | _Sleep", "httpx.Response | None", T]


@dataclass(frozen=True)
class _Call:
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


@dataclass(frozen=True)
class _Sleep:
    seconds: float


def _request(call: _Call) -> Generator[_Call | _Sleep, httpx.Response | None, httpx.Response]:
    response = yield call
    assert response is not None
    return response


def _transport_error(exc: httpx.HTTPError, request: _Call) -> TransportError:
    where = f"{request.method} {request.path}"
    err: TransportError
    if isinstance(exc, httpx.TimeoutException):
        err = Timeout(f"{where}: no answer in time ({type(exc).__name__})")
    else:
        err = TransportError(f"{where}: {str(exc) or type(exc).__name__}")
    err.__cause__ = exc
    return err


# ----------------------------------------------------------------------------- answers


def _problem(response: httpx.Response) -> dict[str, Any]:
    try:
        body = response.json()
    except ValueError:
        return {}
    return body if isinstance(body, dict) else {}


def _raise_for_status(response: httpx.Response, *, build_failed_on_422: bool = False) -> None:
    """Raise the :class:`APIError` an error answer stands for (nothing for 1xx-3xx)."""
    status = response.status_code
    if status < 400:
        return
    body = _problem(response)
    title = str(body.get("title") or response.reason_phrase or f"HTTP {status}")
    detail = body.get("detail")
    if detail is None and not body:
        detail = response.text[:500] or None
    kind = str(body.get("type") or "about:blank")
    cls: type[APIError] = APIError
    if status == 404:
        cls = NotFound
    elif status == 422 and build_failed_on_422:
        cls = BuildFailed
        detail = body.get("error") or detail
    raise cls(status, title, None if detail is None else str(detail), type=kind, body=body)


def _raise_for_dag_status(response: httpx.Response, path: str) -> None:
    """The checks of a ``GET /dag/{id}`` answer: an error (422: the build failed), or
    anything but 200 (a 304 is dealt with before)."""
    _raise_for_status(response, build_failed_on_422=True)
    if response.status_code != 200:
        raise APIError(
            response.status_code,
            "Unexpected answer",
            f"GET {path} answered {response.status_code}, not 200",
        )


def _json_object(response: httpx.Response, **kwargs: bool) -> dict[str, Any]:
    _raise_for_status(response, **kwargs)
    try:
        body = response.json()
    except ValueError:
        body = None
    if not isinstance(body, dict):
        raise APIError(
            response.status_code,
            "Unexpected answer",
            f"{response.request.method} {response.request.url.path} did not answer a JSON object",
        )
    return body


# ----------------------------------------------------------------------------- uploads


def _mesh_part(mesh: MeshInput) -> tuple[str, bytes | IO[bytes], str]:
    """The multipart ``mesh`` field: (file name, bytes or open binary file, media type).

    The server tells the mesh type by the name's extension, else by sniffing the bytes.
    """
    octet = "application/octet-stream"
    if isinstance(mesh, bytes | bytearray | memoryview):
        return "mesh", bytes(mesh), octet
    if isinstance(mesh, str | os.PathLike):
        path = Path(mesh)
        return path.name, path.read_bytes(), octet
    trimesh = sys.modules.get("trimesh")
    if trimesh is not None and isinstance(mesh, trimesh.Trimesh):
        data = mesh.export(file_type="ply")
        return "mesh.ply", data if isinstance(data, bytes) else bytes(data), octet
    if hasattr(mesh, "read"):
        name = getattr(mesh, "name", None)
        filename = Path(name).name if isinstance(name, str) and name else "mesh"
        if isinstance(mesh, io.TextIOBase):
            raise TypeError("the mesh file object must be opened in binary mode ('rb')")
        return filename, mesh, octet
    raise TypeError(
        "mesh must be a path, bytes, a binary file object or a trimesh.Trimesh, "
        f"not {type(mesh).__name__}"
    )


def _build_form(depth: int, bounds: Sequence[float] | None) -> dict[str, str]:
    form = {"depth": str(operator.index(depth))}
    if bounds is not None:
        values = [float(v) for v in bounds]
        if len(values) != 4:
            raise ValueError(f"bounds must be (x, y, z, side), not {len(values)} numbers")
        form["bounds"] = ",".join(repr(v) for v in values)
    return form


# ----------------------------------------------------------------------------- cache


class DagCache:
    """Downloaded DAG files by ETag, one file per (server, id), written atomically.

    An entry is the ETag, a newline, then the ``.svdag`` bytes. Best effort: a cache
    that cannot be read or written is as good as an empty one.
    """

    def __init__(self, directory: Path) -> None:
        self.directory = directory

    def path(self, base_url: str, dag_id: str) -> Path:
        key = hashlib.sha256(f"{base_url}\n{dag_id}".encode()).hexdigest()[:40]
        return self.directory / f"{key}.entry"

    def read(self, path: Path) -> tuple[str, bytes] | None:
        try:
            raw = path.read_bytes()
        except OSError:
            return None
        etag, newline, data = raw.partition(b"\n")
        if not newline or not etag:
            return None
        return etag.decode("latin-1"), data

    def write(self, path: Path, etag: str, data: bytes) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(etag.encode("latin-1") + b"\n")
                    f.write(data)
                os.replace(tmp, path)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        except (OSError, UnicodeEncodeError):
            pass

    def drop(self, path: Path) -> None:
        with contextlib.suppress(OSError):
            path.unlink(missing_ok=True)


def _default_cache_dir() -> Path:
    import platformdirs

    return platformdirs.user_cache_path("svdag") / "dags"


# ----------------------------------------------------------------------------- jobs


def _time(value: Any) -> datetime | None:
    if not isinstance(value, str):
        return None
    try:
        return datetime.fromisoformat(value)
    except ValueError:
        return None


@dataclass
class _JobFields:
    """What ``GET /jobs/{id}`` says about a build job."""

    id: str
    status: str = "queued"
    """``queued``, ``running``, ``done`` or ``failed``."""
    progress: float = 0.0
    """Fraction of the build done, 0..1."""
    stage: str = ""
    """What the build is doing (``queued``, ``load``, ``voxelize``, ...)."""
    error: str | None = None
    """Why the job failed; ``None`` unless failed."""
    created_at: datetime | None = None
    started_at: datetime | None = None
    finished_at: datetime | None = None
    data: dict[str, Any] = field(default_factory=dict)
    """The whole job object as the server sent it."""

    def _update(self, body: Mapping[str, Any]) -> None:
        self.id = str(body.get("id", self.id))
        self.status = str(body.get("status", self.status))
        self.progress = float(body.get("progress") or 0.0)
        self.stage = str(body.get("stage") or "")
        error = body.get("error")
        self.error = None if error is None else str(error)
        self.created_at = _time(body.get("created_at"))
        self.started_at = _time(body.get("started_at"))
        self.finished_at = _time(body.get("finished_at"))
        self.data = dict(body)

    @property
    def done(self) -> bool:
        """True once the job ended (``done`` or ``failed``)."""
        return self.status in ("done", "failed")

    def __repr__(self) -> str:
        return (
            f"<{type(self).__name__} {self.id} {self.status} "
            f"{self.progress:.0%}{' ' + self.stage if self.stage else ''}>"
        )


def _build_failed(body: Mapping[str, Any]) -> BuildFailed:
    return BuildFailed(
        422,
        "Build failed",
        str(body.get("error") or "the build failed"),
        body=dict(body),
    )


# ----------------------------------------------------------------------------- flows


class _Core:
    """What both clients do, as flows (see the module docstring)."""

    def __init__(self, base_url: str, cache_dir: str | os.PathLike[str] | Literal[False] | None):
        self.base_url = str(base_url).rstrip("/")
        if cache_dir is False:
            self.cache: DagCache | None = None
        else:
            self.cache = DagCache(Path(cache_dir) if cache_dir else _default_cache_dir())

    @staticmethod
    def _id_path(prefix: str, job_id: str, suffix: str = "") -> str:
        if not isinstance(job_id, str) or not job_id:
            raise ValueError(f"a job or DAG id must be a non-empty string, not {job_id!r}")
        return f"{prefix}/{quote(job_id, safe='')}{suffix}"

    def submit(
        self, mesh: MeshInput, depth: int, bounds: Sequence[float] | None
    ) -> _Flow[dict[str, Any]]:
        form = _build_form(depth, bounds)
        part = _mesh_part(mesh)
        response = yield from _request(_Call("POST", "/build", files={"mesh": part}, data=form))
        body = _json_object(response)
        if "id" not in body:
            raise APIError(response.status_code, "Unexpected answer", "POST /build gave no id")
        return body

    def job(self, job_id: str) -> _Flow[dict[str, Any]]:
        response = yield from _request(_Call("GET", self._id_path("/jobs", job_id)))
        return _json_object(response)

    def wait(
        self,
        body: dict[str, Any],
        timeout: float | None,
        progress: bool,
        observe: Callable[[dict[str, Any]], None] | None = None,
    ) -> _Flow[dict[str, Any]]:
        """Poll the job until it ends; the last job object. Raises on failure or timeout.

        ``observe`` is called with every job object read, the first one included.
        """
        job_id = str(body["id"])
        deadline = None if timeout is None else time.monotonic() + timeout
        delay = POLL_FIRST
        bar = _progress_bar(job_id) if progress else None
        try:
            while True:
                if observe is not None:
                    observe(body)
                if bar is not None:
                    _show(bar, body)
                status = body.get("status")
                if status == "done":
                    return body
                if status == "failed":
                    raise _build_failed(body)
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    raise Timeout(
                        f"job {job_id} is still {status} ({float(body.get('progress') or 0):.0%}"
                        f", {body.get('stage')}) after {timeout:g} s"
                    )
                pause = delay if deadline is None else min(delay, deadline - now)
                yield _Sleep(pause)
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
        then: _Flow[T],
    ) -> _Flow[T]:
        """:meth:`wait` for the job, then the flow ``then`` (not started before)."""
        yield from self.wait(body, timeout, progress, observe)
        return (yield from then)

    def dag(self, dag_id: str, progress: bool = False) -> _Flow[DAG]:
        """Download a DAG, sending the cached ETag; a 304 reads the cached file."""
        path = self._id_path("/dag", dag_id)
        label = f"{dag_id[:12]} download" if progress else None
        entry_path = self.cache.path(self.base_url, dag_id) if self.cache else None
        entry = self.cache.read(entry_path) if self.cache and entry_path else None
        headers = {"If-None-Match": entry[0]} if entry else None
        response = yield from _request(_Call("GET", path, headers=headers, progress=label))
        if response.status_code == 304 and entry is not None:
            try:
                return DAG(entry[1])
            except FormatError:
                assert self.cache is not None and entry_path is not None
                self.cache.drop(entry_path)
                response = yield from _request(_Call("GET", path, progress=label))
        _raise_for_dag_status(response, path)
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

    def download(self, dag_id: str, target: Path, progress: bool = False) -> _Flow[Path]:
        """Save a DAG's file at ``target``, streamed to disk (never whole in memory) and
        checked (magic, header, crc) before it replaces ``target``."""
        path = self._id_path("/dag", dag_id)
        label = f"{dag_id[:12]} download" if progress else None
        part = target.with_name(f".{target.name}.part")
        try:
            response = yield from _request(_Call("GET", path, progress=label, sink=part))
            _raise_for_dag_status(response, path)
            _check_file(part, dag_id)
            os.replace(part, target)
        finally:
            part.unlink(missing_ok=True)
        return target

    def build(
        self,
        mesh: MeshInput,
        depth: int,
        bounds: Sequence[float] | None,
        timeout: float | None,
        progress: bool,
    ) -> _Flow[DAG]:
        body = yield from self.submit(mesh, depth, bounds)
        body = yield from self.wait(body, timeout, progress)
        return (yield from self.dag(str(body["id"]), progress))

    def stats(self, dag_id: str) -> _Flow[dict[str, Any]]:
        response = yield from _request(_Call("GET", self._id_path("/dag", dag_id, "/stats")))
        return _json_object(response, build_failed_on_422=True)

    def raycast(
        self, dag_id: str, origins: ArrayLike, directions: ArrayLike
    ) -> _Flow[tuple[NDArray[np.float32], NDArray[np.int32]]]:
        """Trace rays on the server (``POST /dag/{id}/rays`` with an ``.npy`` body)."""
        path = self._id_path("/dag", dag_id, "/rays")
        body = _rays_npy(origins, directions)
        headers = {"Content-Type": NPY_TYPE, "Accept": NPY_TYPE}
        response = yield from _request(_Call("POST", path, headers=headers, content=body))
        _raise_for_status(response, build_failed_on_422=_build_failed_answer(response))
        return _hits_of(response, path)

    def render(self, dag_id: str, params: Mapping[str, str | int]) -> _Flow[bytes]:
        """A PNG of a DAG (``GET /dag/{id}/render.png``)."""
        path = self._id_path("/dag", dag_id, "/render.png")
        response = yield from _request(_Call("GET", path, params=params))
        _raise_for_status(response, build_failed_on_422=_build_failed_answer(response))
        data = response.content
        if response.status_code != 200 or not data.startswith(PNG_SIGNATURE):
            raise APIError(
                response.status_code,
                "Unexpected answer",
                f"GET {path} answered {response.status_code} without a PNG",
            )
        return data

    def list(self, limit: int | None) -> _Flow[builtins.list[dict[str, Any]]]:
        """Every stored DAG (up to ``limit``), newest first, following the pages."""
        items: builtins.list[dict[str, Any]] = []
        cursor: str | None = None
        while limit is None or len(items) < limit:
            page = PAGE_SIZE if limit is None else max(1, min(PAGE_SIZE, limit - len(items)))
            params: dict[str, str | int] = {"limit": page}
            if cursor is not None:
                params["cursor"] = cursor
            response = yield from _request(_Call("GET", "/dags", params=params))
            body = _json_object(response)
            batch = body.get("items")
            if not isinstance(batch, builtins.list):
                raise APIError(response.status_code, "Unexpected answer", "GET /dags gave no items")
            items.extend(item for item in batch if isinstance(item, dict))
            cursor = body.get("next_cursor")
            if not cursor or not batch:
                break
        return items if limit is None else items[:limit]


# ----------------------------------------------------------------------------- rays


def _rays_npy(origins: ArrayLike, directions: ArrayLike) -> bytes:
    """The ``.npy`` body of ``POST /dag/{id}/rays``: float32 (n, 6), ``ox oy oz dx dy dz``.

    ``origins`` and ``directions`` are (n, 3) (or broadcast to it, e.g. one origin).
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    if o.shape[-1:] != (3,) or d.shape[-1:] != (3,):
        raise ValueError(
            f"origins and directions must be (n, 3) arrays, not {o.shape} and {d.shape}"
        )
    o, d = np.broadcast_arrays(o.reshape(-1, 3), d.reshape(-1, 3))
    rays = np.concatenate([o, d], axis=1).astype("<f4")
    buf = io.BytesIO()
    np.save(buf, rays, allow_pickle=False)
    return buf.getvalue()


def _build_failed_answer(response: httpx.Response) -> bool:
    """Whether a 422 says the DAG's build failed (not that the request was bad)."""
    return response.status_code == 422 and _problem(response).get("job_status") == "failed"


def _hits_of(response: httpx.Response, path: str) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
    """``(t (n,) float32, voxel (n, 3) int32)`` of an ``.npy`` answer of records t, voxel."""
    try:
        records = np.load(io.BytesIO(response.content), allow_pickle=False)
        t = np.ascontiguousarray(records["t"], dtype=np.float32).reshape(-1)
        voxel = np.ascontiguousarray(records["voxel"], dtype=np.int32).reshape(-1, 3)
    except (ValueError, KeyError, IndexError, TypeError, EOFError, OSError) as exc:
        raise APIError(
            response.status_code,
            "Unexpected answer",
            f"POST {path} did not answer an .npy array of records t, voxel ({exc})",
        ) from None
    return t, voxel


def _render_params(
    width: int | None,
    height: int | None,
    azimuth: float | None,
    elevation: float | None,
    fov: float | None,
    shadows: bool | None,
    ao: int | None,
) -> dict[str, str | int]:
    """The query of ``GET /dag/{id}/render.png``: the given parameters (server defaults
    for the others)."""
    params: dict[str, str | int] = {}
    for name, value in (("width", width), ("height", height), ("ao", ao)):
        if value is not None:
            params[name] = operator.index(value)
    for name, angle in (("azimuth", azimuth), ("elevation", elevation), ("fov", fov)):
        if angle is not None:
            params[name] = repr(float(angle))
    if shadows is not None:
        params["shadows"] = "true" if shadows else "false"
    return params


def _progress_bar(job_id: str) -> tqdm[Any]:
    from tqdm.auto import tqdm

    bar: tqdm[Any] = tqdm(
        total=100,
        desc=job_id[:12],
        unit="%",
        bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}]",
        file=sys.stderr,
    )
    return bar


def _download_bar(label: str | None, response: httpx.Response) -> tqdm[Any]:
    """A byte progress bar of a download (a disabled one without a label)."""
    from tqdm.auto import tqdm

    length = response.headers.get("content-length")
    total = int(length) if length and length.isdigit() else None
    bar: tqdm[Any] = tqdm(
        total=total,
        desc=label,
        unit="B",
        unit_scale=True,
        unit_divisor=1024,
        file=sys.stderr,
        disable=label is None,
    )
    return bar


class _Sink:
    """Where a streamed body goes: a file (``write`` is True), or nowhere (False: the
    caller keeps the chunks)."""

    def __init__(self, path: Path | None) -> None:
        self._file: IO[bytes] | None = open(path, "wb") if path is not None else None  # noqa: SIM115

    def write(self, chunk: bytes) -> bool:
        if self._file is None:
            return False
        self._file.write(chunk)
        return True

    def __enter__(self) -> _Sink:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._file is not None:
            self._file.close()


def _check_file(path: Path, dag_id: str) -> None:
    """Magic, header and crc of a downloaded file, read through a memory map."""
    import mmap

    try:
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
            view = memoryview(m)
            try:
                fmt.decode(view)  # the result (a view of the map) is dropped at once
            finally:
                view.release()
    except FormatError as exc:
        raise FormatError(f"the server sent a malformed .svdag file for {dag_id}: {exc}") from exc
    except (ValueError, OSError) as exc:  # an empty file cannot be mapped
        raise FormatError(f"the server sent a malformed .svdag file for {dag_id}: {exc}") from None


def _streamed(response: httpx.Response, chunks: list[bytes]) -> httpx.Response:
    """A read response from the raw chunks of a streamed one."""
    return httpx.Response(
        response.status_code,
        headers=response.headers,
        content=b"".join(chunks),
        request=response.request,
        extensions=response.extensions,
    )


def _show(bar: tqdm[Any], body: Mapping[str, Any]) -> None:
    value = 100.0 * max(0.0, min(1.0, float(body.get("progress") or 0.0)))
    if body.get("status") == "done":
        value = 100.0
    status, stage = str(body.get("status")), str(body.get("stage") or "")
    where = status if stage in ("", status) else f"{status}: {stage}"
    bar.n = round(value, 1)
    bar.set_description_str(f"{str(body.get('id'))[:12]} {where}", refresh=False)
    bar.refresh()


# ----------------------------------------------------------------------------- clients


def _headers(token: str | None) -> dict[str, str]:
    headers = {"User-Agent": f"svdag/{__version__}"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    return headers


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
        self._core = _Core(base_url, cache_dir)
        self._http = httpx.Client(
            base_url=self._core.base_url,
            timeout=timeout,
            headers=_headers(token),
            transport=transport,
        )

    @property
    def base_url(self) -> str:
        return self._core.base_url

    def _run(self, flow: _Flow[T]) -> T:
        try:
            step = next(flow)
            while True:
                if isinstance(step, _Sleep):
                    time.sleep(step.seconds)
                    step = flow.send(None)
                    continue
                try:
                    response = self._send(step)
                except httpx.HTTPError as exc:
                    step = flow.throw(_transport_error(exc, step))
                else:
                    step = flow.send(response)
        except StopIteration as stop:
            result: T = stop.value
            return result
        finally:
            flow.close()

    def _send(self, call: _Call) -> httpx.Response:
        request = self._http.build_request(
            call.method,
            call.path,
            params=call.params,
            headers=call.headers,
            files=call.files,
            data=call.data,
            content=call.content,
        )
        streamed = call.progress is not None or call.sink is not None
        response = self._http.send(request, stream=streamed)
        if not streamed:
            return response
        try:
            if response.status_code != 200:
                response.read()
                return response
            chunks: list[bytes] = []
            with _download_bar(call.progress, response) as bar, _Sink(call.sink) as sink:
                for chunk in response.iter_raw():
                    if not sink.write(chunk):
                        chunks.append(chunk)
                    bar.update(len(chunk))
            return _streamed(response, chunks)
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

        Raises:
            BuildFailed: the build failed (``detail`` is the job's message).
            Timeout: the build did not end within ``timeout``.
            APIError: the server refused the upload (bad depth, bounds or mesh: 422).
        """
        if wait:
            return self._run(self._core.build(mesh, depth, bounds, timeout, progress))
        return Job(self, self._run(self._core.submit(mesh, depth, bounds)))

    def job(self, job_id: str) -> Job:
        """The build job ``job_id`` as the server sees it now."""
        return Job(self, self._run(self._core.job(job_id)))

    def dag(self, dag_id: str, *, progress: bool = False) -> DAG:
        """Download the DAG ``dag_id`` (a 304 on the cached ETag reads the cached file).

        Args:
            dag_id: the build id.
            progress: show a download progress bar (tqdm, on stderr).

        Raises:
            NotFound: no such DAG. BuildFailed: its build failed.
            APIError: 409 while it is not built yet.
        """
        return self._run(self._core.dag(dag_id, progress))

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
        return self._run(self._core.download(dag_id, Path(path), progress))

    def stats(self, dag_id: str) -> dict[str, Any]:
        """The DAG's statistics: ``{"id", "size", "etag", "options", "stats", ...times}``."""
        return self._run(self._core.stats(dag_id))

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
        return self._run(self._core.raycast(dag_id, origins, directions))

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

        Returns:
            The PNG file's bytes.

        Raises:
            NotFound: no such DAG. BuildFailed: its build failed. APIError: 409 not
            built yet; 422 bad parameters.
        """
        params = _render_params(width, height, azimuth, elevation, fov, shadows, ao)
        return self._run(self._core.render(dag_id, params))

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
        return self._run(self._core.list(limit))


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
        self._core = _Core(base_url, cache_dir)
        self._http = httpx.AsyncClient(
            base_url=self._core.base_url,
            timeout=timeout,
            headers=_headers(token),
            transport=transport,
        )

    @property
    def base_url(self) -> str:
        return self._core.base_url

    async def _run(self, flow: _Flow[T]) -> T:
        try:
            step = next(flow)
            while True:
                if isinstance(step, _Sleep):
                    await asyncio.sleep(step.seconds)
                    step = flow.send(None)
                    continue
                try:
                    response = await self._send(step)
                except httpx.HTTPError as exc:
                    step = flow.throw(_transport_error(exc, step))
                else:
                    step = flow.send(response)
        except StopIteration as stop:
            result: T = stop.value
            return result
        finally:
            flow.close()

    async def _send(self, call: _Call) -> httpx.Response:
        request = self._http.build_request(
            call.method,
            call.path,
            params=call.params,
            headers=call.headers,
            files=call.files,
            data=call.data,
            content=call.content,
        )
        streamed = call.progress is not None or call.sink is not None
        response = await self._http.send(request, stream=streamed)
        if not streamed:
            return response
        try:
            if response.status_code != 200:
                await response.aread()
                return response
            chunks: list[bytes] = []
            with _download_bar(call.progress, response) as bar, _Sink(call.sink) as sink:
                async for chunk in response.aiter_raw():
                    if not sink.write(chunk):
                        chunks.append(chunk)
                    bar.update(len(chunk))
            return _streamed(response, chunks)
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
    ) -> DAG | AsyncJob:
        """Upload a mesh and build its DAG (see :meth:`Client.build`)."""
        if wait:
            return await self._run(self._core.build(mesh, depth, bounds, timeout, progress))
        return AsyncJob(self, await self._run(self._core.submit(mesh, depth, bounds)))

    async def job(self, job_id: str) -> AsyncJob:
        """The build job ``job_id`` as the server sees it now."""
        return AsyncJob(self, await self._run(self._core.job(job_id)))

    async def dag(self, dag_id: str, *, progress: bool = False) -> DAG:
        """Download the DAG ``dag_id`` (see :meth:`Client.dag`)."""
        return await self._run(self._core.dag(dag_id, progress))

    async def download(
        self, dag_id: str, path: str | os.PathLike[str], *, progress: bool = False
    ) -> Path:
        """Save the DAG file ``dag_id`` at ``path``, streamed (see :meth:`Client.download`)."""
        return await self._run(self._core.download(dag_id, Path(path), progress))

    async def stats(self, dag_id: str) -> dict[str, Any]:
        """The DAG's statistics (see :meth:`Client.stats`)."""
        return await self._run(self._core.stats(dag_id))

    async def raycast(
        self, dag_id: str, origins: ArrayLike, directions: ArrayLike
    ) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
        """Trace rays through the DAG on the server (see :meth:`Client.raycast`)."""
        return await self._run(self._core.raycast(dag_id, origins, directions))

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
    ) -> bytes:
        """A PNG of the DAG rendered by the server (see :meth:`Client.render`)."""
        params = _render_params(width, height, azimuth, elevation, fov, shadows, ao)
        return await self._run(self._core.render(dag_id, params))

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
        return await self._run(self._core.list(limit))


class Job(_JobFields):
    """A build job of a :class:`Client`: ``id``, ``status``, ``progress``, ``stage``, ``error``."""

    def __init__(self, client: Client, body: Mapping[str, Any]) -> None:
        super().__init__(id=str(body["id"]))
        self._client = client
        self._update(body)

    def refresh(self) -> Job:
        """Read the job's state from the server again; returns the job."""
        self._update(self._client._run(self._client._core.job(self.id)))
        return self

    def wait(self, timeout: float | None = None, progress: bool = False) -> DAG:
        """Poll (backing off) until the job ends; then download and return its DAG.

        Raises:
            BuildFailed: the job failed. Timeout: not ended within ``timeout`` seconds.
        """
        core = self._client._core
        then = core.dag(self.id, progress)
        return self._client._run(
            core.wait_then(dict(self.data), timeout, progress, self._update, then)
        )

    def download(
        self,
        path: str | os.PathLike[str],
        *,
        timeout: float | None = None,
        progress: bool = False,
    ) -> Path:
        """Poll until the job ends, then save its DAG file at ``path`` (streamed: never
        whole in memory; see :meth:`Client.download`).

        Raises:
            BuildFailed: the job failed. Timeout: not ended within ``timeout`` seconds.
        """
        core = self._client._core
        then = core.download(self.id, Path(path), progress)
        return self._client._run(
            core.wait_then(dict(self.data), timeout, progress, self._update, then)
        )

    def result(self) -> DAG:
        """The DAG of the finished job, without waiting.

        Raises:
            BuildFailed: the job failed. APIError: (409) not finished yet.
        """
        if self.status == "failed":
            raise _build_failed(self.data)
        return self._client._run(self._client._core.dag(self.id))


class AsyncJob(_JobFields):
    """A build job of an :class:`AsyncClient`; its methods are awaitable."""

    def __init__(self, client: AsyncClient, body: Mapping[str, Any]) -> None:
        super().__init__(id=str(body["id"]))
        self._client = client
        self._update(body)

    async def refresh(self) -> AsyncJob:
        """Read the job's state from the server again; returns the job."""
        self._update(await self._client._run(self._client._core.job(self.id)))
        return self

    async def wait(self, timeout: float | None = None, progress: bool = False) -> DAG:
        """Poll until the job ends; then download and return its DAG (see :meth:`Job.wait`)."""
        core = self._client._core
        then = core.dag(self.id, progress)
        return await self._client._run(
            core.wait_then(dict(self.data), timeout, progress, self._update, then)
        )

    async def download(
        self,
        path: str | os.PathLike[str],
        *,
        timeout: float | None = None,
        progress: bool = False,
    ) -> Path:
        """Poll until the job ends, then save its DAG file (see :meth:`Job.download`)."""
        core = self._client._core
        then = core.download(self.id, Path(path), progress)
        return await self._client._run(
            core.wait_then(dict(self.data), timeout, progress, self._update, then)
        )

    async def result(self) -> DAG:
        """The DAG of the finished job, without waiting (see :meth:`Job.result`)."""
        if self.status == "failed":
            raise _build_failed(self.data)
        return await self._client._run(self._client._core.dag(self.id))

"""Parsing an uploaded mesh where limits hold: in a checker process of its own.

An upload is parsed at once (to answer 422 before it is queued) by a long-lived checker
process with an address-space limit (``RLIMIT_AS``) and killed past a time limit, so
that no mesh makes the API process itself grow. :class:`CheckerPool` keeps a few such
processes (started on first use with ``python -m svdag_service.builder.mesh_check``,
which imports the mesh reader once) and replaces one that dies or is killed. A
request and its answer are one JSON line each on the checker's stdin and stdout.

The checker reads the mesh with :func:`~svdag_service.builder.mesh.load_triangles` and
fits its grid with :func:`~svdag_service.builder.pipeline.grid_for`, as a build would,
so a mesh the build would refuse (zero extent, coordinates out of range) is refused
at upload.
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import queue
import resource
import select
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from svdag_service.builder.mesh import MeshError
from svdag_service.builder.mesh_errors import MeshOutOfMemory, MeshReaderMissing, MeshTooLarge
from svdag_service.settings import Settings

log = logging.getLogger(__name__)

CHECKERS = 2
"""Checker processes per API process (the API checks at most two uploads at once)."""
START_SECONDS = 300.0
"""Longest wait for a new checker to import the mesh reader (a busy machine)."""
_MESSAGE_CHARS = 2000
_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


class CheckerUnavailable(RuntimeError):
    """No checker process could be started (the server's fault, not the mesh's)."""


@dataclass(frozen=True)
class MeshSummary:
    """What the checker found in a mesh that passed.

    Attributes:
        triangles: the triangle count, every instance counted (0 for a voxel grid).
        low: mesh coordinates of the bounding box's minimum corner.
        high: mesh coordinates of its maximum corner.
        depth: a voxel grid's own depth (None for a mesh).
        voxels: a voxel grid's set voxels, where known (None for a mesh).
    """

    triangles: int
    low: tuple[float, float, float]
    high: tuple[float, float, float]
    depth: int | None = None
    voxels: int | None = None


@dataclass(frozen=True)
class CheckRequest:
    """One upload to check: the file, its type and the build's depth and bounds; for a
    voxel grid, ``full`` false reads its headers alone (a large file)."""

    path: str
    file_type: str
    depth: int
    bounds: list[float] | None = None
    full: bool = True


def check_upload(request: CheckRequest, settings: Settings) -> MeshSummary:
    """Parse the upload in a checker process under the settings' limits.

    Raises:
        MeshTooLarge: the mesh declares too much, or its parse ran out of the checker's
            memory (``check_upload_memory_bytes``) or time (``check_upload_seconds``).
        MeshError: the mesh is unusable; the message says why.
        CheckerUnavailable: no checker process could be started.
    """
    return pool_for(settings).check(request)


_pools: dict[tuple[int, float, tuple[tuple[str, str], ...]], CheckerPool] = {}
_pools_lock = threading.Lock()


def pool_for(settings: Settings) -> CheckerPool:
    """This process's checker pool for these settings (made on first use)."""
    env = tuple(sorted(settings.to_env().items()))
    key = (settings.check_upload_memory_bytes, settings.check_upload_seconds, env)
    with _pools_lock:
        pool = _pools.get(key)
        if pool is None:
            pool = _pools[key] = CheckerPool(
                settings.check_upload_memory_bytes, settings.check_upload_seconds, dict(env)
            )
            atexit.register(pool.close)
        return pool


class CheckerPool:
    """Up to :data:`CHECKERS` checker processes, each used by one thread at a time."""

    def __init__(self, memory_bytes: int, seconds: float, env: dict[str, str]) -> None:
        """``env``: ``SVDAG_*`` variables for the checkers (their mesh limits)."""
        self.memory_bytes = memory_bytes
        self.seconds = seconds
        self.env = {**os.environ, **env, **dict.fromkeys(_THREAD_VARIABLES, "1")}
        self._slots: queue.LifoQueue[_Checker | None] = queue.LifoQueue()
        self._all: list[_Checker] = []
        self._lock = threading.Lock()
        for _ in range(CHECKERS):
            self._slots.put(None)

    def check(self, request: CheckRequest) -> MeshSummary:
        """Check one upload (waiting for a free checker first)."""
        checker = self._slots.get()
        try:
            if checker is None or not checker.alive():
                checker = self._start()
            reply = checker.ask(request, self.seconds)
            if reply.get("end"):
                checker.kill()
        except _CheckerLost as lost:
            checker = None
            raise MeshTooLarge(lost.message) from None
        finally:
            if checker is not None and not checker.alive():
                checker = None
            self._slots.put(checker)
        return _summary_of(reply)

    def _start(self) -> _Checker:
        checker = _Checker(self.memory_bytes, self.env)
        with self._lock:
            self._all = [c for c in self._all if c.alive()] + [checker]
        return checker

    def pids(self) -> list[int]:
        """Process ids of the live checkers (for the tests)."""
        with self._lock:
            return [c.proc.pid for c in self._all if c.alive()]

    def close(self) -> None:
        """End every checker."""
        with self._lock:
            for checker in self._all:
                checker.kill()


class _CheckerLost(Exception):
    """The checker died or was killed during a check; ``message`` says why to the user."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class _Checker:
    """One checker process and its pipes."""

    def __init__(self, memory_bytes: int, env: dict[str, str]) -> None:
        self.memory_bytes = memory_bytes
        self.proc = subprocess.Popen(
            [sys.executable, "-m", __name__, str(memory_bytes)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
            close_fds=True,
        )
        self._pending = b""
        try:
            self._read_line(time.monotonic() + START_SECONDS)
        except _CheckerLost:
            self.kill()
            raise CheckerUnavailable("the mesh checker process could not start") from None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def ask(self, request: CheckRequest, seconds: float) -> dict[str, Any]:
        """Send one request and wait for its answer; past ``seconds`` the checker is killed."""
        assert self.proc.stdin is not None
        line = json.dumps(request.__dict__).encode() + b"\n"
        try:
            self.proc.stdin.write(line)
            self.proc.stdin.flush()
        except OSError:
            self.kill()
            raise _CheckerLost(self._memory_message()) from None
        try:
            return self._read_line(time.monotonic() + seconds)
        except TimeoutError:
            self.kill()
            raise _CheckerLost(
                f"the mesh takes longer than {seconds:g} s to parse at upload"
            ) from None

    def _read_line(self, deadline: float) -> dict[str, Any]:
        stdout = self.proc.stdout
        assert stdout is not None
        fd = stdout.fileno()
        while b"\n" not in self._pending:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError
            readable, _, _ = select.select([fd], [], [], left)
            if not readable:
                continue
            chunk = os.read(fd, 65536)
            if not chunk:
                code = self.proc.wait()
                log.warning("a mesh checker process ended with status %s", code)
                raise _CheckerLost(self._memory_message())
            self._pending += chunk
        line, _, self._pending = self._pending.partition(b"\n")
        reply: dict[str, Any] = json.loads(line)
        return reply

    def _memory_message(self) -> str:
        return (
            "the mesh needs more memory to parse than the upload check allows "
            f"({self.memory_bytes // (1024 * 1024)} MiB)"
        )

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        for pipe in (self.proc.stdin, self.proc.stdout):
            if pipe is not None:
                pipe.close()


def _summary_of(reply: dict[str, Any]) -> MeshSummary:
    """The checker's answer as a summary, or the error it reports raised."""
    error = reply.get("error")
    if error == "too_large":
        raise MeshTooLarge(reply["message"])
    if error == "missing":
        raise MeshReaderMissing(reply["message"])
    if error == "internal":
        raise CheckerUnavailable("the mesh check failed on the server")
    if error is not None:
        raise MeshError(reply["message"])
    low, high = reply["low"], reply["high"]
    depth, voxels = reply.get("depth"), reply.get("voxels")
    return MeshSummary(
        triangles=int(reply["triangles"]),
        low=(float(low[0]), float(low[1]), float(low[2])),
        high=(float(high[0]), float(high[1]), float(high[2])),
        depth=None if depth is None else int(depth),
        voxels=None if voxels is None else int(voxels),
    )


# ----------------------------------------------------------------------------- the checker


def _check_one(request: dict[str, Any]) -> dict[str, Any]:
    """Parse one upload; its summary or ``{"error": ..., "message": ...}``."""
    from svdag_service.builder.grid_inputs import GRID_TYPES
    from svdag_service.builder.mesh import load_triangles
    from svdag_service.builder.pipeline import grid_for

    if request["file_type"] in GRID_TYPES:
        return _check_grid(request)
    with open(request["path"], "rb") as f:
        data = f.read()
    triangles = load_triangles(data, request["file_type"])
    b = request.get("bounds")
    bounds = None if b is None else (float(b[0]), float(b[1]), float(b[2]), float(b[3]))
    grid_for(triangles, int(request["depth"]), bounds)
    points = triangles.reshape(-1, 3)
    return {
        "triangles": int(triangles.shape[0]),
        "low": points.min(axis=0).tolist(),
        "high": points.max(axis=0).tolist(),
    }


def _check_grid(request: dict[str, Any]) -> dict[str, Any]:
    """A voxel grid's depth and voxels: every voxel read (``full``) or its headers alone."""
    from svdag_service.builder.grid_inputs import GridLimits, inspect_grid, load_grid

    limits = GridLimits.from_settings(Settings(), checking=True)
    path, kind = Path(request["path"]), request["file_type"]
    if not request.get("full", True):
        summary = inspect_grid(path, kind, limits)
        return {"triangles": 0, "low": [0.0] * 3, "high": [0.0] * 3, **summary.__dict__}
    grid = load_grid(path, kind, limits)
    side = grid.voxel_size * (1 << grid.summary.depth)
    return {
        "triangles": 0,
        "low": list(grid.origin),
        "high": [c + side for c in grid.origin],
        "depth": grid.summary.depth,
        "voxels": grid.summary.voxels,
    }


def _answer(request: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """The reply to ``request`` and whether this checker must end after sending it (its
    memory may be exhausted or fragmented)."""
    try:
        return _check_one(request), False
    except MeshTooLarge as exc:
        message = str(exc)[:_MESSAGE_CHARS]
        return {"error": "too_large", "message": message}, isinstance(exc, MeshOutOfMemory)
    except MeshReaderMissing as exc:
        return {"error": "missing", "message": str(exc)[:_MESSAGE_CHARS]}, False
    except MeshError as exc:
        return {"error": "mesh", "message": str(exc)[:_MESSAGE_CHARS]}, False
    except MemoryError:
        return {"error": "too_large", "message": "the mesh needs too much memory to parse"}, True
    except RecursionError:
        return {"error": "mesh", "message": "the mesh is nested too deeply to parse"}, True
    except Exception:
        log.exception("the mesh check of %s failed", request.get("path"))
        return {"error": "internal"}, True


def serve(memory_bytes: int, requests: IO[bytes], replies: IO[bytes]) -> None:
    """The checker's loop: limit this process's address space, import the reader, say
    ready, then answer each request line until ``requests`` ends."""
    resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, memory_bytes))
    import trimesh  # noqa: F401

    import svdag_service.builder.grid_inputs
    import svdag_service.builder.mesh
    import svdag_service.builder.pipeline  # noqa: F401

    replies.write(b'{"ready": true}\n')
    replies.flush()
    for line in requests:
        reply, end = _answer(json.loads(line))
        replies.write(json.dumps({**reply, "end": end}).encode() + b"\n")
        replies.flush()
        if end:
            return


def main() -> None:
    """``python -m svdag_service.builder.mesh_check MEMORY_BYTES``: a checker process.
    Its replies go to the stdout it was given; anything else printed goes to stderr."""
    logging.basicConfig(level=logging.WARNING)
    replies = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    serve(int(sys.argv[1]), sys.stdin.buffer, replies)


if __name__ == "__main__":
    main()

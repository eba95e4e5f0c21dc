"""The builder child: a long-lived process that has the OpenCL programs loaded and builds
what its worker sends, one request at a time.

The worker (:class:`~svdag_service.worker.process.Builder`) starts it with
:func:`builder_main` and talks to it over one duplex pipe in the messages of
:mod:`svdag_service.worker.messages`:

- the child sends :class:`~.messages.Ready` (with its OpenCL device) once it has built a
  warm-up mesh and traced its test rays;
- the worker sends a :class:`~.messages.BuildRequest`;
- the child answers with any number of :class:`~.messages.Progress` (the stages of the
  build, then ``trace`` for the test rays) and then either :class:`~.messages.Done`,
  followed by the DAG's bytes as one ``send_bytes`` message, or
  :class:`~.messages.Failed` with the reason for a person;
- anything else the worker sends is ignored; the child returns when the pipe closes, and
  ends at once when its worker dies: a thread of the child waits on a second pipe, the
  *lifeline*, whose only writer the worker holds, and sees it close with the worker.
  (``PR_SET_PDEATHSIG`` is no substitute: it fires when the worker's *thread* that
  started the child ends, which a worker shutting down does while it gives its job
  back.)
"""

from __future__ import annotations

import contextlib
import multiprocessing.connection
import os
import signal
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from svdag_service.worker.constants import (
    BUILD_SHARE,
    PROGRESS_EVERY_SECONDS,
    TEST_RAY_SEED,
    WARMUP_DEPTH,
    WARMUP_OBJ,
    WARMUP_TEST_RAY_SAMPLE,
    WARMUP_TEST_RAYS,
)
from svdag_service.worker.messages import BuildRequest, Done, Failed, Progress, Ready

if TYPE_CHECKING:
    from svdag_service.builder.pipeline import BuildResult


def _watch_lifeline(lifeline: multiprocessing.connection.Connection) -> None:
    """End this process as soon as the worker holding the lifeline's other end is gone."""

    def watch() -> None:
        with contextlib.suppress(EOFError, OSError):
            while True:
                lifeline.recv_bytes()
        os._exit(0)

    threading.Thread(target=watch, name="svdag-lifeline", daemon=True).start()


def _device_name(device: Any) -> str:
    if isinstance(device, dict):
        return str(device.get("device") or device)
    return str(device)


class ProgressSender:
    """The build's progress callback: sends :class:`~.messages.Progress` on a pipe, on
    each new stage and otherwise at most every ``PROGRESS_EVERY_SECONDS``.

    ``scale`` multiplies the fractions (the build's share of a job that also traces).
    """

    def __init__(self, conn: multiprocessing.connection.Connection, scale: float = 1.0) -> None:
        self.conn = conn
        self.last = 0.0
        self.stage = ""
        self.scale = scale

    def __call__(self, stage: str, fraction: float) -> None:
        now = time.monotonic()
        if stage != self.stage or now - self.last >= PROGRESS_EVERY_SECONDS:
            self.last, self.stage = now, stage
            self.conn.send(Progress(stage, float(fraction) * self.scale))

    def job(self, stage: str, fraction: float) -> None:
        """Send ``fraction`` of the whole job (not scaled) at once."""
        self.last, self.stage = time.monotonic(), stage
        self.conn.send(Progress(stage, float(fraction)))


def builder_main(
    conn: multiprocessing.connection.Connection,
    lifeline: multiprocessing.connection.Connection,
    parent: int,
) -> None:
    """The builder child's main: warm up, send :class:`~.messages.Ready`, then answer
    each :class:`~.messages.BuildRequest` until the pipe closes (see the module's text).

    Args:
        conn: the child's end of the worker's pipe.
        lifeline: the reading end of the worker's lifeline (nothing is ever sent on it).
        parent: the worker's pid; the child returns at once if it is not its parent
            (the worker died before the child started watching the lifeline).
    """
    _watch_lifeline(lifeline)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if os.getppid() != parent:
        return
    from svdag_opencl.device import configure

    from svdag_service.settings import Settings

    configure(Settings().opencl_platform)  # (the worker's settings: its environment)
    conn.send(Ready(_warm_up()))
    while True:
        try:
            message = conn.recv()
        except EOFError:
            return
        if isinstance(message, BuildRequest):
            _send_reply(conn, build_reply(message, conn))


def _warm_up() -> str:
    """Build (and trace) a one-triangle mesh: the OpenCL programs and Embree load here.

    Returns:
        The name of the OpenCL device the builds run on.
    """
    from svdag_service.builder.pipeline import BuildOptions, build_mesh
    from svdag_service.tracer.testrays import check_build

    warm = build_mesh(WARMUP_OBJ, BuildOptions(depth=WARMUP_DEPTH), file_type="obj")
    if warm.triangles is not None:
        check_build(
            warm.data, warm.triangles, count=WARMUP_TEST_RAYS, sample=WARMUP_TEST_RAY_SAMPLE
        )
    return _device_name(warm.stats.get("device", "unknown"))


def _send_reply(conn: multiprocessing.connection.Connection, reply: BuildResult | Failed) -> None:
    """Send :class:`~.messages.Done` and the DAG's bytes, or the :class:`~.messages.Failed`."""
    if isinstance(reply, Failed):
        conn.send(reply)
        return
    conn.send(Done(reply.stats))
    conn.send_bytes(reply.data)


def build_reply(
    request: BuildRequest, conn: multiprocessing.connection.Connection
) -> BuildResult | Failed:
    """Build one request in the builder child, sending its progress on ``conn``.

    Returns:
        The built DAG (``stats["rays"]`` when test rays were asked for and it was built
        from triangles, not a voxel grid), or why it failed.
    """
    progress = ProgressSender(conn, BUILD_SHARE if request.test_rays > 0 else 1.0)
    result = _build(request, progress)
    if isinstance(result, Failed) or request.test_rays <= 0 or result.triangles is None:
        return result  # a voxel grid has no triangles to check rays against
    try:
        rays = _trace_test_rays(result, request.test_rays, request.test_ray_sample, progress)
    except MemoryError:
        return Failed("the test rays ran out of memory; try fewer (SVDAG_TEST_RAYS)")
    except Exception as exc:
        return Failed(f"tracing the test rays failed: {type(exc).__name__}: {exc}")
    result.stats["rays"] = rays
    return result


def _build(request: BuildRequest, progress: ProgressSender) -> BuildResult | Failed:
    """The build of ``request``, or why it failed (the mesh, memory, the options, a bug)."""
    from svdag_service.builder.mesh import MeshError
    from svdag_service.builder.pipeline import BuildOptions, build_mesh

    try:
        data = Path(request.path).read_bytes()
        return build_mesh(
            data,
            BuildOptions(
                depth=request.depth,
                bounds=request.bounds,
                colors=request.colors,
                color_error=request.color_error,
                encoding=request.encoding,
            ),
            file_type=request.file_type,
            progress=progress,
        )
    except MeshError as exc:
        return Failed(f"the {_input_name(request)} cannot be built: {exc}")
    except MemoryError:
        return Failed("the build ran out of memory; try a smaller depth")
    except OverflowError as exc:  # beyond what the encoding can address
        return Failed(f"the DAG cannot be written: {exc}")
    except ValueError as exc:
        return Failed(f"bad build options: {exc}")
    except Exception as exc:
        return Failed(f"the build failed: {type(exc).__name__}: {exc}")


def _input_name(request: BuildRequest) -> str:
    from svdag_service.builder.grid_inputs import GRID_TYPES

    return f"{request.file_type} voxel grid" if request.file_type in GRID_TYPES else "mesh"


def _trace_test_rays(
    result: BuildResult, count: int, sample: int, progress: ProgressSender
) -> dict[str, Any]:
    """The build's ``rays`` statistics (see :func:`~svdag_service.tracer.testrays.check_build`)."""
    from svdag_service.tracer import tracing
    from svdag_service.tracer.testrays import check_build

    if result.triangles is None:
        raise ValueError("the build returned no triangles to check the test rays against")
    progress.job("trace", BUILD_SHARE)
    try:
        rays = check_build(
            result.data, result.triangles, count=count, sample=sample,
            seed=TEST_RAY_SEED,
        )  # fmt: skip
    finally:
        tracing.clear_cache()  # the next build is another DAG: free this one's device copy
    progress.job("trace", 1.0)
    return rays

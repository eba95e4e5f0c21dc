"""The build worker: takes jobs from the queue and builds them in a child process.

One worker process (``svdag worker``) runs a Huey consumer with one thread. For each
message it claims the job (a lease in the job state), hands the build to its
*builder*, a long-lived child process that has the OpenCL programs loaded, and
renews the lease while the build runs. The child is what a time limit or a crash
kills: on ``SVDAG_JOB_TIMEOUT`` it is killed and the job fails with a message; if
it dies (a signal, out of memory) the job fails with the signal's name; either way
a fresh child is started and the next job goes on. If the worker process itself is
killed, its child dies with it (``PR_SET_PDEATHSIG``), the lease runs out, and
another worker's maintenance thread puts the job back in the queue
(:meth:`~svdag_service.jobs.state.JobState.reap`), up to ``max_attempts`` times.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeAlias

from svdag.exceptions import FormatError
from svdag_service.jobs.factory import open_job_state
from svdag_service.jobs.huey_queue import JobQueue
from svdag_service.jobs.models import Lease, WorkerInfo
from svdag_service.jobs.state import JobState
from svdag_service.settings import Settings
from svdag_service.storage.store import DagStore

if TYPE_CHECKING:
    from svdag_service.builder.pipeline import BuildResult

log = logging.getLogger("svdag.worker")

Tick: TypeAlias = Callable[[str, float], bool]
"""``tick(stage, progress) -> bool``: renew the lease; ``False`` once it is lost."""

_WARMUP_OBJ = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
_PROGRESS_EVERY = 0.2  # seconds between progress messages from the builder
_BUILD_SHARE = 0.9  # share of a job's progress the build takes when test rays follow it
_TEST_RAY_SEED = 0


def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its parent dies (no-op elsewhere)."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG


def _device_name(device: Any) -> str:
    if isinstance(device, dict):
        return str(device.get("device") or device)
    return str(device)


class _ProgressSender:
    """The builder's progress callback: forwards (stage, fraction), at most every 0.2 s.

    ``scale`` multiplies the fractions (the build's share of a job that also traces).
    """

    def __init__(self, conn: multiprocessing.connection.Connection, scale: float = 1.0) -> None:
        self.conn = conn
        self.last = 0.0
        self.stage = ""
        self.scale = scale

    def __call__(self, stage: str, fraction: float) -> None:
        now = time.monotonic()
        if stage != self.stage or now - self.last >= _PROGRESS_EVERY:
            self.last, self.stage = now, stage
            self.conn.send(("progress", stage, float(fraction) * self.scale))

    def job(self, stage: str, fraction: float) -> None:
        """Send ``fraction`` of the whole job (not scaled) at once."""
        self.last, self.stage = time.monotonic(), stage
        self.conn.send(("progress", stage, float(fraction)))


def rays_failure(stats: Mapping[str, Any]) -> str | None:
    """Why a build fails its test rays, or ``None`` when it passes (or traced none).

    Args:
        stats: the build's statistics; ``stats["rays"]`` is
            :func:`svdag_service.tracer.testrays.check_build`'s dict, if any.

    Returns:
        The job's error message when ``violations > 0``: that many checked rays hit the
        mesh before (or without) hitting a voxel, so the DAG misses part of the mesh.
    """
    rays = stats.get("rays")
    if not isinstance(rays, Mapping):
        return None
    violations = int(rays.get("violations") or 0)
    if violations <= 0:
        return None
    checked = int(rays.get("checked") or 0)
    return (
        f"the DAG failed its test rays: {violations} of {checked} rays checked against the "
        "mesh hit a triangle before any voxel (or no voxel at all), so the DAG misses part "
        "of the mesh; this is a bug in the builder, the DAG was not stored"
    )


def _trace_test_rays(
    result: BuildResult, count: int, sample: int, progress: _ProgressSender
) -> dict[str, Any]:
    """The build's ``rays`` statistics (see :func:`~svdag_service.tracer.testrays.check_build`)."""
    from svdag_service.tracer.testrays import check_build

    if result.triangles is None:
        raise ValueError("the build returned no triangles to check the test rays against")
    progress.job("trace", _BUILD_SHARE)
    from svdag_service.tracer import tracing as trace

    try:
        rays = check_build(
            result.data, result.triangles, count=count, sample=sample, seed=_TEST_RAY_SEED
        )
    finally:
        trace.clear_cache()  # the next build is another DAG: free this one's device copy
    progress.job("trace", 1.0)
    return rays


def builder_main(conn: multiprocessing.connection.Connection, parent: int) -> None:
    """The builder child: warm up OpenCL, then build what the worker sends, one at a time.

    Messages from the worker: ``("build", request)`` with ``path``, ``file_type``,
    ``depth``, ``bounds``, and ``test_rays`` / ``test_ray_sample`` (rays traced after
    the build, and how many of them are checked against the mesh: ``stats["rays"]``).
    Replies: ``("ready", device)`` once, then per build any number of
    ``("progress", stage, fraction)`` (stages of the build, then ``trace``) and one
    ``("done", data, stats)`` or ``("error", message)``.
    """
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if os.getppid() != parent:
        return
    from svdag_service.builder.pipeline import BuildOptions, build_mesh
    from svdag_service.tracer.testrays import check_build

    warm = build_mesh(_WARMUP_OBJ, BuildOptions(depth=2), file_type="obj")
    if warm.triangles is not None:  # the tracer's program and Embree loaded too
        check_build(warm.data, warm.triangles, count=64, sample=8)
    conn.send(("ready", _device_name(warm.stats.get("device", "unknown"))))
    while True:
        try:
            message = conn.recv()
        except EOFError:
            return
        if message[0] != "build":
            continue
        reply = _build_reply(message[1], conn)
        if reply[0] == "done":
            # The DAG goes as raw bytes after its stats: pickled, a gigabyte-sized
            # file would be copied once more on each side.
            conn.send(("done", reply[2]))
            conn.send_bytes(reply[1])
        else:
            conn.send(reply)


def _build_reply(
    request: dict[str, Any], conn: multiprocessing.connection.Connection
) -> tuple[Any, ...]:
    """Build one request in the builder child, sending its progress on ``conn``.

    Returns:
        The one reply to send: ``("done", data, stats)`` (``stats["rays"]`` when test
        rays were asked for) or ``("error", message)``.
    """
    from svdag_service.builder.mesh import MeshError
    from svdag_service.builder.pipeline import BuildOptions, build_mesh

    test_rays = int(request.get("test_rays") or 0)
    test_ray_sample = int(request.get("test_ray_sample") or 0)
    progress = _ProgressSender(conn, _BUILD_SHARE if test_rays > 0 else 1.0)
    bounds = request.get("bounds")
    try:
        data = Path(request["path"]).read_bytes()
        result = build_mesh(
            data,
            BuildOptions(depth=int(request["depth"]), bounds=tuple(bounds) if bounds else None),
            file_type=request.get("file_type"),
            progress=progress,
        )
    except MeshError as exc:
        return ("error", f"the mesh cannot be built: {exc}")
    except MemoryError:
        return ("error", "the build ran out of memory; try a smaller depth")
    except ValueError as exc:
        return ("error", f"bad build options: {exc}")
    except Exception as exc:
        return ("error", f"the build failed: {type(exc).__name__}: {exc}")
    if test_rays > 0:
        try:
            rays = _trace_test_rays(result, test_rays, test_ray_sample, progress)
        except MemoryError:
            return ("error", "the test rays ran out of memory; try fewer (SVDAG_TEST_RAYS)")
        except Exception as exc:
            return ("error", f"tracing the test rays failed: {type(exc).__name__}: {exc}")
        result.stats["rays"] = rays
    return ("done", result.data, result.stats)


@dataclass
class Outcome:
    """How one build ended."""

    kind: Literal["done", "error", "crashed", "timeout", "lost"]
    message: str = ""
    data: bytes = b""
    stats: dict[str, Any] = field(default_factory=dict)


class Builder:
    """The worker's builder child process: started on demand, replaced when it dies."""

    def __init__(self, startup_timeout: float) -> None:
        self._ctx = multiprocessing.get_context("spawn")
        self._proc: BaseProcess | None = None
        self._conn: multiprocessing.connection.Connection | None = None
        self.device: str | None = None
        self.startup_timeout = startup_timeout

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def start(self, tick: Tick | None = None, tick_seconds: float = 1.0) -> bool:
        """Start a fresh child and wait until its OpenCL programs are loaded.

        Args:
            tick: ``tick("start", 0.0) -> bool`` called every ``tick_seconds`` while the
                child starts (a worker holding a lease renews it there); ``False``
                abandons the start.

        Returns:
            ``True`` once the child is ready; ``False`` when ``tick`` abandoned it.

        Raises:
            RuntimeError: the child exited or did not get ready in ``startup_timeout``.
        """
        self.stop()
        parent_conn, child_conn = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=builder_main, args=(child_conn, os.getpid()), name="svdag-builder", daemon=True
        )
        proc.start()
        child_conn.close()
        self._proc, self._conn = proc, parent_conn
        deadline = time.monotonic() + self.startup_timeout
        while not parent_conn.poll(max(0.0, min(tick_seconds, deadline - time.monotonic()))):
            if time.monotonic() >= deadline:
                self.stop()
                raise RuntimeError(
                    f"the build process did not start in {self.startup_timeout:.0f} s "
                    "(SVDAG_BUILDER_START_TIMEOUT)"
                )
            if tick is not None and not tick("start", 0.0):
                self.stop()
                return False
        try:
            message = parent_conn.recv()
        except EOFError:
            proc.join(5)
            code = proc.exitcode
            self.stop()
            raise RuntimeError(
                f"the build process exited while starting ({_exit_text(code)})"
            ) from None
        self.device = str(message[1])
        log.info("builder pid %s ready on %s", proc.pid, self.device)
        return True

    def stop(self) -> None:
        """Kill the child (if any)."""
        if self._proc is not None:
            if self._proc.is_alive():
                self._proc.kill()
            self._proc.join(5)
        if self._conn is not None:
            self._conn.close()
        self._proc = self._conn = None

    def run(
        self,
        request: dict[str, Any],
        timeout: float,
        tick: Tick,
        tick_seconds: float,
    ) -> Outcome:
        """Build ``request`` in the child (started first if it is not running).

        Args:
            request: what :func:`builder_main` expects.
            timeout: seconds the build may take, counted once the child is ready.
            tick: ``tick(stage, progress) -> bool`` called every ``tick_seconds``, while
                a child starts too; returning ``False`` abandons the build (the lease
                was lost).
        """
        if not self.alive() and not self.start(tick, tick_seconds):
            return Outcome("lost", "the job's lease was taken over by another worker")
        assert self._conn is not None and self._proc is not None
        conn = self._conn
        conn.send(("build", request))
        deadline = time.monotonic() + timeout
        stage, progress = "load", 0.0
        next_tick = time.monotonic()
        while True:
            now = time.monotonic()
            if now >= next_tick:
                if not tick(stage, progress):
                    self.stop()
                    return Outcome("lost", "the job's lease was taken over by another worker")
                next_tick = now + tick_seconds
            if now >= deadline:
                self.stop()
                return Outcome(
                    "timeout",
                    f"the build took longer than the time limit of {timeout:g} s "
                    "(SVDAG_JOB_TIMEOUT) and was stopped; try a smaller depth",
                )
            try:
                ready = conn.poll(max(0.0, min(next_tick, deadline) - now))
                message = conn.recv() if ready else None
            except (EOFError, OSError):
                message = None
                ready = True
            if not ready:
                continue
            if message is None:
                self._proc.join(5)
                code = self._proc.exitcode
                self.stop()
                return Outcome(
                    "crashed",
                    f"the build process crashed ({_exit_text(code)}) while building "
                    f"(stage {stage}, {progress:.0%} done); the mesh may need more memory "
                    "than the worker has: try a smaller depth",
                )
            if message[0] == "progress":
                stage, progress = str(message[1]), float(message[2])
            elif message[0] == "done":
                try:
                    data = conn.recv_bytes()  # the DAG follows its stats
                except (EOFError, OSError):
                    self.stop()
                    return Outcome("crashed", "the build process died while sending the DAG")
                return Outcome("done", data=data, stats=message[1])
            elif message[0] == "error":
                return Outcome("error", str(message[1]))


def _exit_text(code: int | None) -> str:
    if code is None:
        return "no exit status"
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


class Worker:
    """One worker process: the consumer loop, its builder and its maintenance thread."""

    def __init__(self, settings: Settings) -> None:
        settings.prepare()
        self.settings = settings
        self.id = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.state: JobState = open_job_state(settings)
        self.queue = JobQueue(settings, handler=self.handle)
        self.store = DagStore(settings.dags_dir, settings.tmp_dir, settings.store_max_bytes)
        self.builder = Builder(settings.builder_start_timeout)
        self.current: Lease | None = None
        self._stop = threading.Event()
        self._stale_after = max(60.0, 4 * settings.lease_seconds)
        self._start_backoff = 1.0

    @property
    def _tick_seconds(self) -> float:
        return max(0.05, min(self.settings.lease_seconds / 4, 5.0))

    def handle(self, job_id: str) -> None:
        """Build one job, if it is still queued (the queue's task).

        The builder child is made ready before the job is claimed, so that its start-up
        (seconds to minutes with a cold OpenCL cache) never eats into the job's lease or
        its time limit; it is started again as soon as a build kills it.
        """
        if not self._builder_ready():
            self.queue.enqueue(job_id)  # not claimed: another worker (or this one later)
            self._stop.wait(self._start_backoff)
            self._start_backoff = min(2 * self._start_backoff, 60.0)
            return
        self._start_backoff = 1.0
        lease = self.state.claim(job_id, self.id, self.settings.lease_seconds)
        if lease is None:
            log.info("job %s is not queued any more; message dropped", job_id)
            return
        self.current = lease
        log.info("job %s: attempt %d", job_id, lease.attempt)
        try:
            self._build(lease)
        except Exception as exc:
            log.exception("job %s: internal error", job_id)
            self.state.fail(job_id, f"internal error in the worker: {exc}", lease)
            self._drop_upload(job_id)
        except BaseException:
            self._give_back(lease)
            raise
        finally:
            self.current = None
        self._builder_ready()

    def _builder_ready(self) -> bool:
        """Start the builder child unless it runs; ``False`` (logged) when it cannot start."""
        if self.builder.alive():
            return True
        try:
            return self.builder.start()
        except RuntimeError as exc:
            log.error("%s; retrying before the next job", exc)
            return False

    def _give_back(self, lease: Lease) -> None:
        self.builder.stop()
        if self.state.release(lease):
            self.queue.enqueue(lease.job_id)
            log.info("job %s given back to the queue", lease.job_id)

    def _drop_upload(self, job_id: str) -> None:
        (self.settings.uploads_dir / job_id).unlink(missing_ok=True)

    def _build(self, lease: Lease) -> None:
        job = self.state.get(lease.job_id)
        if job is None:
            return
        upload = self.settings.uploads_dir / job.id
        if not upload.is_file():
            self.state.fail(
                job.id,
                "the uploaded mesh is missing from the data directory; upload it again",
                lease,
            )
            return
        request = {
            "path": str(upload),
            "file_type": job.options.get("type"),
            "depth": job.options["depth"],
            "bounds": job.options.get("bounds"),
            "test_rays": self.settings.test_rays,
            "test_ray_sample": self.settings.test_ray_sample,
        }

        def tick(stage: str, progress: float) -> bool:
            return self.state.heartbeat(lease, stage, progress, self.settings.lease_seconds)

        started = time.monotonic()
        outcome = self.builder.run(request, self.settings.job_timeout, tick, self._tick_seconds)
        if outcome.kind == "done":
            failure = rays_failure(outcome.stats)
            if failure is not None:
                outcome = Outcome("error", failure, stats=outcome.stats)
        if outcome.kind != "lost":
            self.state.observe_build(time.monotonic() - started, outcome.kind)
        if outcome.kind == "lost":
            log.warning("job %s: %s", job.id, outcome.message)
            return
        if outcome.kind != "done":
            log.warning("job %s failed: %s", job.id, outcome.message)
            self.state.fail(job.id, outcome.message, lease)
            self._drop_upload(job.id)
            return
        self.state.heartbeat(lease, "store", 1.0, self.settings.lease_seconds)
        meta = {
            "id": job.id,
            "options": job.options,
            "stats": outcome.stats,
            "created_at": job.created_at,
            "started_at": time.time() if job.started_at is None else job.started_at,
            "finished_at": time.time(),
        }
        try:
            stored = self.store.put(job.id, outcome.data, meta)
        except FormatError as exc:
            self.state.fail(job.id, f"the builder produced an invalid .svdag file: {exc}", lease)
            self._drop_upload(job.id)
            return
        self.store.enforce_quota(
            protect={job.id} | self.state.running_ids(), on_evict=self.state.delete
        )
        if not self.state.complete(lease, stored.size, stored.etag):
            log.warning(
                "job %s: built, but its lease was taken over; left to the other worker", job.id
            )
            return
        self._drop_upload(job.id)
        log.info("job %s done: %d bytes", job.id, stored.size)

    def maintain_once(self, now: float | None = None) -> None:
        """Report this worker alive and put jobs of lost workers back in the queue."""
        now = time.time() if now is None else now
        current = self.current
        self.state.worker_seen(
            WorkerInfo(
                self.id,
                socket.gethostname(),
                os.getpid(),
                self.builder.device,
                current.job_id if current else None,
                now,
            )
        )
        reaped = self.state.reap(now, self.settings.max_attempts)
        for job_id in reaped.requeued:
            log.warning("job %s: its worker stopped renewing the lease; queued again", job_id)
            self.queue.enqueue(job_id)
        for job_id in reaped.failed:
            self._drop_upload(job_id)

    def requeue_lost_messages(self, now: float | None = None) -> None:
        """Re-send messages for queued jobs that have none (an enqueue lost in a crash)."""
        now = time.time() if now is None else now
        stale = self.state.stale_queued(now - self._stale_after)
        if not stale:
            return
        pending = self.queue.pending_ids()
        for job_id in stale:
            if job_id not in pending:
                log.warning("job %s: queued without a message; enqueued again", job_id)
                self.queue.enqueue(job_id)
        self.state.mark_enqueued(stale, now)

    def _maintenance(self) -> None:
        interval = self._tick_seconds
        last_stale = 0.0
        while not self._stop.wait(interval):
            try:
                self.maintain_once()
                if time.monotonic() - last_stale > self._stale_after / 2:
                    last_stale = time.monotonic()
                    self.requeue_lost_messages()
            except Exception:
                log.exception("maintenance failed; retrying")

    def run(self) -> int:
        """Serve the queue until SIGTERM or SIGINT; returns the exit status."""
        self._builder_ready()
        self.maintain_once()
        self.requeue_lost_messages()
        thread = threading.Thread(target=self._maintenance, name="svdag-maintenance", daemon=True)
        thread.start()
        consumer = self.queue.consumer(self.settings.queue_poll_seconds)
        log.info("worker %s ready (device %s)", self.id, self.builder.device)
        try:
            consumer.run()
        finally:
            self._stop.set()
            lease = self.current
            if lease is not None:
                self._give_back(lease)
            self.builder.stop()
            with contextlib.suppress(Exception):
                self.state.worker_gone(self.id)
        return 0


def run_worker(settings: Settings) -> int:
    """``svdag worker``: one worker process on ``settings``."""
    logging.basicConfig(
        level=settings.log_level.upper(),
        format="%(asctime)s %(levelname)s %(name)s [%(process)d] %(message)s",
    )
    return Worker(settings).run()

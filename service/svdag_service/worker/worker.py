"""The build worker: takes jobs from the queue and builds them in a child process.

One worker process (``svdag worker``) runs a Huey consumer with one thread. For each
message it claims the job (a lease in the job state), hands the build to its
*builder*, a long-lived child process that has the OpenCL programs loaded
(:mod:`~svdag_service.worker.process`, :mod:`~svdag_service.worker.child`), and renews
the lease while the build runs. The child is what a time limit or a crash kills: at the
build's time limit (:meth:`Settings.job_time_limit`, by depth) it is killed and the job
fails with a message; if it dies (a
signal, out of memory) the job fails with the signal's name; either way a fresh child
is started and the next job goes on. If the worker process itself is killed, its child
dies with it (``PR_SET_PDEATHSIG``), the lease runs out, and another worker's
maintenance thread puts the job back in the queue
(:meth:`~svdag_service.jobs.state.JobState.reap`), up to ``max_attempts`` times.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Mapping
from typing import Any, cast

from svdag.exceptions import FormatError
from svdag_service.jobs.factory import open_job_state
from svdag_service.jobs.huey_queue import JobQueue
from svdag_service.jobs.models import Job, JobStatus, Lease, WorkerInfo
from svdag_service.jobs.state import JobState
from svdag_service.settings import Settings
from svdag_service.storage.disk import is_full, stale_scratch_seconds, sweep
from svdag_service.storage.store import DagStore
from svdag_service.worker.constants import (
    SHUTDOWN_WAIT_SECONDS,
    START_BACKOFF_MAX_SECONDS,
    START_BACKOFF_SECONDS,
    heartbeat_seconds,
    maintenance_seconds,
    stale_after,
)
from svdag_service.worker.keepalive import lease_kept
from svdag_service.worker.messages import BuildRequest
from svdag_service.worker.process import Builder, Outcome

__all__ = ["Builder", "Outcome", "Worker", "rays_failure", "run_worker"]

log = logging.getLogger("svdag.worker")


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


class Worker:
    """One worker process: the consumer loop, its builder and its maintenance thread."""

    def __init__(self, settings: Settings) -> None:
        settings.prepare()
        sweep(settings.tmp_dir, stale_scratch_seconds(settings.body_max_seconds))
        self.settings = settings
        self.id = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.state: JobState = open_job_state(settings)
        self.queue = JobQueue(settings, handler=self.handle)
        self.store = DagStore(settings.dags_dir, settings.tmp_dir, settings.store_max_bytes)
        self.builder = Builder(settings.builder_start_timeout)
        self.current: Lease | None = None
        self._stop = threading.Event()
        self._stale_after = stale_after(settings.lease_seconds)
        self._start_backoff = START_BACKOFF_SECONDS

    @property
    def _tick_seconds(self) -> float:
        return heartbeat_seconds(self.settings.lease_seconds)

    # ------------------------------------------------------------------ one job

    def handle(self, job_id: str) -> None:
        """Build one job, if it is still queued (the queue's task).

        The builder child is made ready before the job is claimed, so that its start-up
        (seconds to minutes with a cold OpenCL cache) never eats into the job's lease or
        its time limit; it is started again as soon as a build kills it.
        """
        if not self._builder_ready():
            self.queue.enqueue(job_id)  # not claimed: another worker (or this one later)
            self._stop.wait(self._start_backoff)
            self._start_backoff = min(2 * self._start_backoff, START_BACKOFF_MAX_SECONDS)
            return
        self._start_backoff = START_BACKOFF_SECONDS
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
            self._fail(job_id, f"internal error in the worker: {exc}", lease)
        except BaseException:
            self._give_back(lease)
            raise
        finally:
            self.current = None
        self._builder_ready()

    def _builder_ready(self) -> bool:
        """Start the builder child unless it runs (or the worker is stopping); ``False``
        (logged) when it cannot start."""
        if self.builder.alive():
            return True
        if self._stop.is_set():
            return False
        try:
            return self.builder.start()
        except RuntimeError as exc:
            log.error("%s; retrying before the next job", exc)
            return False

    def _wait_for_current_job(self, consumer: Any) -> None:
        """Let the consumer's threads end: one building gives its job back at its next
        tick (at most a second away), so that no other thread touches the builder."""
        deadline = time.monotonic() + SHUTDOWN_WAIT_SECONDS
        for _, thread in getattr(consumer, "worker_threads", []):
            thread.join(max(0.0, deadline - time.monotonic()))

    def _give_back(self, lease: Lease) -> None:
        """Put the job back in the queue, then stop its build: released first, so that
        the build's end (the child killed) cannot fail the job."""
        released = self.state.release(lease)
        self.builder.stop()
        if released:
            self.queue.enqueue(lease.job_id)
            log.info("job %s given back to the queue", lease.job_id)

    def _drop_upload(self, job_id: str) -> None:
        (self.settings.uploads_dir / job_id).unlink(missing_ok=True)

    def _fail(self, job_id: str, message: str, lease: Lease) -> None:
        """Fail the job with ``message`` and drop its upload (unless the lease was lost:
        the job is someone else's, or back in the queue, and needs its upload)."""
        if self.state.fail(job_id, message, lease):
            self._drop_upload(job_id)

    def _build(self, lease: Lease) -> None:
        """Build the claimed job, then store its DAG or fail it."""
        job = self.state.get(lease.job_id)
        if job is None:
            return
        request = self._request(job)
        if request is None:
            self.state.fail(
                job.id,
                "the uploaded mesh is missing from the data directory; upload it again",
                lease,
            )
            return
        outcome = self._run_build(request, lease)
        if outcome.kind == "lost" and self._stop.is_set():
            self._give_back(lease)  # the worker is stopping: another one builds it
        elif outcome.kind == "lost":
            self._lost(job.id, outcome.message)
        elif outcome.kind != "done":
            log.warning("job %s failed: %s", job.id, outcome.message)
            self._fail(job.id, outcome.message, lease)
        else:
            self._store(job, outcome, lease)

    def _lost(self, job_id: str, message: str, stored: bool = False) -> None:
        """The job's lease was refused mid-build: cancelled (its upload goes, and the DAG
        when ``stored`` already), or taken over by another worker (which keeps them)."""
        now = self.state.get(job_id)
        if now is not None and now.status == JobStatus.CANCELLED:
            log.info("job %s was cancelled; its build was stopped", job_id)
            self._drop_upload(job_id)
            if stored and not self.store.remove(job_id):
                log.warning("job %s: the cancelled job's DAG is being served; left", job_id)
        else:
            log.warning("job %s: %s", job_id, message)

    def _request(self, job: Job) -> BuildRequest | None:
        """The builder's request for ``job``; ``None`` when its upload is missing."""
        upload = self.settings.uploads_dir / job.id
        if not upload.is_file():
            return None
        bounds = job.options.get("bounds")
        return BuildRequest(
            path=str(upload),
            depth=int(job.options["depth"]),
            file_type=job.options.get("type"),
            bounds=cast("tuple[float, float, float, float]", tuple(bounds)) if bounds else None,
            test_rays=self.settings.test_rays,
            test_ray_sample=self.settings.test_ray_sample,
            colors=bool(job.options.get("colors", False)),
            color_error=int(job.options.get("color_error", 0)),
            encoding=str(job.options.get("encoding", "svdag")),
        )

    def _run_build(self, request: BuildRequest, lease: Lease) -> Outcome:
        """Build ``request`` renewing ``lease``; a DAG that fails its test rays is an
        ``error``. The build's duration and outcome go to the job state's metrics."""

        def tick(stage: str, progress: float) -> bool:
            if self._stop.is_set():
                return False  # stopping: the build is abandoned and the job given back
            return self.state.heartbeat(lease, stage, progress, self.settings.lease_seconds)

        started = time.monotonic()
        limit, reason = self.settings.job_time_limit(request.depth)
        outcome = self.builder.run(request, limit, tick, self._tick_seconds, reason)
        if outcome.kind == "done":
            failure = rays_failure(outcome.stats)
            if failure is not None:
                outcome = Outcome("error", failure, stats=outcome.stats)
        if outcome.kind != "lost":
            self.state.observe_build(time.monotonic() - started, outcome.kind)
        return outcome

    def _store(self, job: Job, outcome: Outcome, lease: Lease) -> None:
        """Store a built DAG, keep the store within its quota and complete the job."""
        if not self.state.heartbeat(lease, "store", 1.0, self.settings.lease_seconds):
            self._lost(job.id, "built, but its lease was lost; the DAG was not stored")
            return
        meta = {
            "id": job.id,
            "options": job.options,
            "stats": outcome.stats,
            "created_at": job.created_at,
            "started_at": time.time() if job.started_at is None else job.started_at,
            "finished_at": time.time(),
        }
        renew = functools.partial(
            self.state.heartbeat, lease, "store", 1.0, self.settings.lease_seconds
        )
        try:
            with lease_kept(renew, self._tick_seconds) as kept:
                stored = self.store.put(job.id, outcome.data, meta)
                self.store.enforce_quota(
                    protect={job.id} | self.state.running_ids(), on_evict=self.state.delete
                )
        except FormatError as exc:
            self._fail(job.id, f"the builder produced an invalid .svdag file: {exc}", lease)
            return
        except OSError as exc:
            log.error("job %s: the DAG could not be stored: %s", job.id, exc)
            self._fail(job.id, _store_failure(exc, len(outcome.data)), lease)
            return
        if kept.lost or not self.state.complete(lease, stored.size, stored.etag):
            self._lost(
                job.id, "built, but its lease was taken over; left to the other worker", True
            )
            return
        self._drop_upload(job.id)
        log.info("job %s done: %d bytes", job.id, stored.size)

    # ------------------------------------------------------------------ maintenance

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
        interval = maintenance_seconds(self.settings.lease_seconds)
        last_stale = 0.0
        while not self._stop.wait(interval):
            try:
                self.maintain_once()
                if time.monotonic() - last_stale > self._stale_after / 2:
                    last_stale = time.monotonic()
                    self.requeue_lost_messages()
            except Exception:
                log.exception("maintenance failed; retrying")

    # ------------------------------------------------------------------ the process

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
            self._wait_for_current_job(consumer)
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


def _store_failure(exc: OSError, size: int) -> str:
    """The job's error when its DAG could not be written (no server path in it)."""
    if is_full(exc):
        return (
            f"the store has no disk space left for this DAG ({size} bytes); the build was "
            "not kept: upload the mesh again later"
        )
    return f"the DAG could not be written to the store ({exc.strerror}); upload the mesh again"

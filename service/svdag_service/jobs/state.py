"""The job state's interface: :class:`JobState`, with leases on running jobs.

:class:`JobState` holds every job's record (status, progress, stage, error,
timestamps) and the lease of a running job. Two implementations:
:class:`~svdag_service.jobs.sqlite_state.SqliteJobState` keeps it in a SQLite file
(WAL) under the data directory, shared by every API process and worker on the
machine; :class:`~svdag_service.jobs.redis_state.RedisJobState` keeps it in Redis,
for many hosts, with the same conditional updates (Lua scripts in place of
``UPDATE ... WHERE``). :func:`~svdag_service.jobs.factory.open_job_state` picks one
from the settings.

The job state, not the queue's message, is the truth: a worker runs a job only after
:meth:`JobState.claim` moved it from ``queued`` to ``running``, so a duplicate
message is harmless, and a message lost with a killed worker is replaced when the
job's lease expires (:meth:`JobState.reap`).

Times are seconds since the epoch (``time.time()``); every process sharing a queue
needs a synchronized clock (leases compare times written by different hosts).
"""

from __future__ import annotations

import base64
import binascii
import json
import sqlite3
from typing import Protocol

from redis.exceptions import RedisError

from svdag_service.jobs.models import (
    BuildDurations,
    Cancellation,
    Job,
    JobStatus,
    Lease,
    Reaped,
    WorkerInfo,
)

REDIS_SCHEMES = ("redis://", "rediss://", "unix://")
"""Queue URLs that name a Redis server (for the job state and the queue alike)."""

WORKER_FORGET_SECONDS = 3600.0
"""A worker not seen for this long before :meth:`JobState.live_workers`'s ``since`` is
dropped from the state (killed without :meth:`JobState.worker_gone`)."""

STATE_ERRORS: tuple[type[Exception], ...] = (OSError, sqlite3.Error, RedisError)
"""What the job state or the queue raise when their store cannot be used (a 503)."""


def lost_worker_error(attempts: int | str) -> str:
    """The error of a job given up after its worker stopped responding ``attempts`` times."""
    return (
        f"the worker building this job stopped responding (killed or crashed) {attempts} "
        "times; giving up. The mesh may need more memory than a worker has: try a smaller depth"
    )


class JobState(Protocol):
    """The shared job records: every operation is atomic against every other process."""

    def create(self, job: Job) -> tuple[Job, bool]:
        """Insert ``job`` as ``queued`` (whatever its status, stage and progress) unless its
        id exists; returns the stored job and whether it is new."""
        ...

    def get(self, job_id: str) -> Job | None: ...

    def resubmit(self, job_id: str, from_status: JobStatus) -> bool:
        """Put a job of status ``from_status`` back to ``queued`` as if new (attempts 0);
        ``False`` if it has another status. For ``failed`` and ``cancelled`` jobs, and
        ``done`` ones whose DAG is no longer stored."""
        ...

    def claim(self, job_id: str, worker: str, lease_seconds: float) -> Lease | None:
        """Move a queued job to running under a new lease; ``None`` if it is not queued."""
        ...

    def heartbeat(self, lease: Lease, stage: str, progress: float, lease_seconds: float) -> bool:
        """Renew the lease and record progress; ``False`` if the lease was lost."""
        ...

    def complete(self, lease: Lease, dag_bytes: int, etag: str) -> bool: ...

    def fail(self, job_id: str, error: str, lease: Lease | None = None) -> bool:
        """Mark a job failed (only under ``lease`` when one is given)."""
        ...

    def cancel(self, job_id: str) -> Cancellation | None:
        """Move a ``queued`` or ``running`` job to ``cancelled``, in one step.

        A running job's lease becomes void: its worker's next :meth:`heartbeat` and
        :meth:`complete` return ``False``, so it abandons the build, and :meth:`reap`
        never requeues it. A ``done``, ``failed`` or ``cancelled`` job is left as it is
        (``changed`` is ``False``). ``None``: no job has that id.
        """
        ...

    def release(self, lease: Lease) -> bool:
        """Give a running job back to the queue without counting the attempt."""
        ...

    def reap(self, now: float, max_attempts: int) -> Reaped:
        """Requeue running jobs whose lease expired before ``now`` (or fail them)."""
        ...

    def stale_queued(self, older_than: float) -> list[str]:
        """Ids of jobs queued (or last re-enqueued) before ``older_than``."""
        ...

    def mark_enqueued(self, job_ids: list[str], now: float) -> None: ...

    def running_ids(self) -> set[str]: ...

    def delete(self, job_id: str) -> None:
        """Forget a ``done``, ``failed`` or ``cancelled`` job and its owners (others are left)."""
        ...

    def list_done(
        self, limit: int, cursor: str | None, owner: str | None = None
    ) -> tuple[list[Job], str | None]:
        """Done jobs, newest first (ties in ``finished_at``: greater id first); returns a page
        and the cursor of the next one. With ``owner``: only the jobs ``owner`` owns."""
        ...

    def add_owner(self, job_id: str, owner: str) -> None:
        """Record ``owner`` (an API key's name) as one of the job's owners; idempotent.

        A job may have several owners: builds are content-addressed, so two keys that
        submit the same mesh and options share one job. Owners stay through
        :meth:`resubmit`, :meth:`cancel` and :meth:`fail`; :meth:`delete` forgets them.
        An unknown ``job_id`` is a no-op (nothing is recorded), so an ownership never
        outlives its job, even one deleted between the caller's create and this call.
        """
        ...

    def remove_owner(self, job_id: str, owner: str) -> set[str]:
        """Drop ``owner``'s ownership of the job (if any); returns the owners that remain."""
        ...

    def owners(self, job_id: str) -> set[str]:
        """The job's owners (empty for an unknown job)."""
        ...

    def active_jobs(self, owner: str) -> int:
        """How many jobs ``owner`` owns are queued or running (:attr:`JobStatus.active`)."""
        ...

    def stored_bytes(self, owner: str) -> int:
        """The sum of ``dag_bytes`` (bytes) of the ``done`` jobs ``owner`` owns."""
        ...

    def worker_seen(self, info: WorkerInfo) -> None:
        """Record (or replace) the worker's record."""
        ...

    def worker_gone(self, worker_id: str) -> None: ...

    def live_workers(self, since: float) -> list[WorkerInfo]:
        """Workers seen at or after ``since``; forgets those silent for
        :data:`WORKER_FORGET_SECONDS` before it."""
        ...

    def ping(self) -> None:
        """Raise if the state cannot be read."""
        ...

    def status_counts(self) -> dict[JobStatus, int]:
        """How many jobs have each status (every :class:`JobStatus`, in its order)."""
        ...

    def observe_build(self, seconds: float, outcome: str) -> None:
        """Add one build's duration to the shared histogram of ``outcome`` builds."""
        ...

    def build_durations(self) -> dict[str, BuildDurations]:
        """The shared build-duration histogram, per outcome (buckets: ``BUILD_BUCKETS``)."""
        ...


class BadCursor(ValueError):
    """A pagination cursor this service did not hand out."""


def encode_cursor(finished_at: float, job_id: str) -> str:
    raw = json.dumps([finished_at, job_id], separators=(",", ":")).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[float, str]:
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        finished_at, job_id = json.loads(raw)
        return float(finished_at), str(job_id)
    except (binascii.Error, ValueError, TypeError) as exc:
        raise BadCursor(
            "the cursor is not one this service handed out; use next_cursor of a previous page"
        ) from exc

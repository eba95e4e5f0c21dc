"""The records of the job state: jobs, leases, workers and build durations.

Times are seconds since the epoch (``time.time()``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any


class JobStatus(StrEnum):
    """Where a job is; the values are what the job state stores and the API returns."""

    QUEUED = "queued"
    """Waiting for a worker to claim it."""
    RUNNING = "running"
    """A worker holds its lease and builds it."""
    DONE = "done"
    """Built: its DAG is (or was, until evicted) in the store."""
    FAILED = "failed"
    """Given up, with an error for a person; it may be submitted again."""
    CANCELLED = "cancelled"
    """Stopped by a client before it finished; it may be submitted again."""

    @property
    def active(self) -> bool:
        """Whether the job is still to be built or being built (queued or running)."""
        return self in (JobStatus.QUEUED, JobStatus.RUNNING)


BUILD_BUCKETS: tuple[float, ...] = (0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600, math.inf)
"""Upper bounds (seconds) of the build-duration histogram's buckets."""


@dataclass
class BuildDurations:
    """Build durations of one outcome: per-bucket counts (not cumulative) and their sum."""

    counts: list[int]
    sum: float

    @property
    def count(self) -> int:
        return sum(self.counts)


@dataclass
class Job:
    """One build job.

    Attributes:
        id: the build id (64 hex digits, the content address of mesh + options).
        status: see :class:`JobStatus`.
        progress: 0..1 of the whole build.
        stage: what the build is doing now (``queued``, ``load``, ``voxelize``, ...).
        error: why the job failed, for a person; ``None`` unless failed.
        options: the canonical build options (``depth``, ``bounds``, ``type``).
        filename: the uploaded file's name, as the client gave it.
        mesh_bytes: size of the upload.
        created_at, started_at, finished_at: epoch seconds (``None`` until reached);
            ``finished_at`` is when it became done, failed or cancelled.
        attempts: how many times a worker started it.
        dag_bytes, etag: size and ETag of the stored DAG once done.
    """

    id: str
    status: JobStatus
    options: dict[str, Any]
    filename: str | None = None
    mesh_bytes: int = 0
    progress: float = 0.0
    stage: str = "queued"
    error: str | None = None
    created_at: float = field(default_factory=time.time)
    started_at: float | None = None
    finished_at: float | None = None
    attempts: int = 0
    worker: str | None = None
    dag_bytes: int | None = None
    etag: str | None = None


@dataclass(frozen=True)
class Lease:
    """A worker's right to run one job until ``expires`` (epoch seconds), renewed by heartbeat."""

    job_id: str
    token: str
    expires: float
    attempt: int


@dataclass(frozen=True)
class Reaped:
    """What :meth:`~svdag_service.jobs.state.JobState.reap` did: jobs to enqueue again and
    jobs given up."""

    requeued: list[str]
    failed: list[str]


@dataclass(frozen=True)
class Cancellation:
    """What :meth:`~svdag_service.jobs.state.JobState.cancel` found and did.

    Attributes:
        job: the job as stored after the call (``cancelled`` when :attr:`changed`).
        previous: its status before the call.
    """

    job: Job
    previous: JobStatus

    @property
    def changed(self) -> bool:
        """Whether this call cancelled the job (it was queued or running)."""
        return self.previous.active


@dataclass(frozen=True)
class WorkerInfo:
    """A worker as it last checked in: its id, host, pid, OpenCL device, current job and
    when (epoch seconds)."""

    id: str
    host: str
    pid: int
    device: str | None
    job: str | None
    seen_at: float

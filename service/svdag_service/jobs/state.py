"""The job queue (Huey) and the shared job state with leases on running jobs.

Two parts, each behind a small interface so that moving to Redis is configuration:

- :class:`JobState` holds every job's record (status, progress, stage, error,
  timestamps) and the lease of a running job. :class:`SqliteJobState` keeps it in a
  SQLite file (WAL) under the data directory, shared by every API process and
  worker on the machine; :class:`~svdag_service.jobs.redis_state.RedisJobState`
  implements the same protocol in Redis, for many hosts, with the same conditional
  updates (Lua scripts in place of ``UPDATE ... WHERE``).
- :class:`JobQueue` carries wake-up messages ("build job X") through Huey
  (``SqliteHuey``, or ``RedisHuey`` when ``SVDAG_QUEUE_URL`` is ``redis://``).
  The job state, not the message, is the truth: a worker runs a job only after
  :meth:`JobState.claim` moved it from ``queued`` to ``running``, so a duplicate
  message is harmless, and a message lost with a killed worker is replaced when
  the job's lease expires (:meth:`JobState.reap`).

Times are seconds since the epoch (``time.time()``); every process sharing a queue
needs a synchronized clock (leases compare times written by different hosts).
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

from redis.exceptions import RedisError

from svdag_service.settings import Settings

JobStatus = Literal["queued", "running", "done", "failed"]
TASK_NAME = "svdag.build"
REDIS_SCHEMES = ("redis://", "rediss://", "unix://")
STATE_ERRORS: tuple[type[Exception], ...] = (OSError, sqlite3.Error, RedisError)
"""What the job state or the queue raise when their store cannot be used (a 503)."""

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


def lost_worker_error(attempts: int | str) -> str:
    """The error of a job given up after its worker stopped responding ``attempts`` times."""
    return (
        f"the worker building this job stopped responding (killed or crashed) {attempts} "
        "times; giving up. The mesh may need more memory than a worker has: try a smaller depth"
    )


@dataclass
class Job:
    """One build job.

    Attributes:
        id: the build id (64 hex digits, the content address of mesh + options).
        status: ``queued``, ``running``, ``done`` or ``failed``.
        progress: 0..1 of the whole build.
        stage: what the build is doing now (``queued``, ``load``, ``voxelize``, ...).
        error: why the job failed, for a person; ``None`` unless failed.
        options: the canonical build options (``depth``, ``bounds``, ``type``).
        filename: the uploaded file's name, as the client gave it.
        mesh_bytes: size of the upload.
        created_at, started_at, finished_at: epoch seconds (``None`` until reached).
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
    """What :meth:`JobState.reap` did: jobs to enqueue again and jobs given up."""

    requeued: list[str]
    failed: list[str]


@dataclass(frozen=True)
class WorkerInfo:
    id: str
    host: str
    pid: int
    device: str | None
    job: str | None
    seen_at: float


class JobState(Protocol):
    """The shared job records: every operation is atomic against every other process."""

    def create(self, job: Job) -> tuple[Job, bool]:
        """Insert ``job`` unless its id exists; returns the stored job and whether it is new."""
        ...

    def get(self, job_id: str) -> Job | None: ...

    def resubmit(self, job_id: str, from_status: JobStatus) -> bool:
        """Put a ``failed`` (or ``done`` but no longer stored) job back to ``queued``."""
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

    def delete(self, job_id: str) -> None: ...

    def list_done(self, limit: int, cursor: str | None) -> tuple[list[Job], str | None]:
        """Done jobs, newest first; returns a page and the cursor of the next one."""
        ...

    def worker_seen(self, info: WorkerInfo) -> None: ...

    def worker_gone(self, worker_id: str) -> None: ...

    def live_workers(self, since: float) -> list[WorkerInfo]: ...

    def ping(self) -> None:
        """Raise if the state cannot be read."""
        ...

    def status_counts(self) -> dict[JobStatus, int]:
        """How many jobs have each status."""
        ...

    def observe_build(self, seconds: float, outcome: str) -> None:
        """Add one build's duration to the shared histogram of ``outcome`` builds."""
        ...

    def build_durations(self) -> dict[str, BuildDurations]:
        """The shared build-duration histogram, per outcome (buckets: ``BUILD_BUCKETS``)."""
        ...


class BadCursor(ValueError):
    """A pagination cursor this service did not hand out."""


_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    status TEXT NOT NULL,
    options TEXT NOT NULL,
    filename TEXT,
    mesh_bytes INTEGER NOT NULL DEFAULT 0,
    progress REAL NOT NULL DEFAULT 0,
    stage TEXT NOT NULL DEFAULT 'queued',
    error TEXT,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    enqueued_at REAL,
    attempts INTEGER NOT NULL DEFAULT 0,
    worker TEXT,
    lease_token TEXT,
    lease_expires REAL,
    dag_bytes INTEGER,
    etag TEXT
);
CREATE INDEX IF NOT EXISTS jobs_by_status_finished ON jobs (status, finished_at, id);
CREATE INDEX IF NOT EXISTS jobs_by_lease ON jobs (status, lease_expires);
CREATE TABLE IF NOT EXISTS workers (
    id TEXT PRIMARY KEY,
    host TEXT NOT NULL,
    pid INTEGER NOT NULL,
    device TEXT,
    job TEXT,
    seen_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS build_durations (
    outcome TEXT PRIMARY KEY,
    counts TEXT NOT NULL,
    sum REAL NOT NULL
);
"""

_JOB_COLUMNS = (
    "id, status, options, filename, mesh_bytes, progress, stage, error, created_at, "
    "started_at, finished_at, attempts, worker, dag_bytes, etag"
)


def _job_of(row: sqlite3.Row) -> Job:
    return Job(
        id=row["id"],
        status=row["status"],
        options=json.loads(row["options"]),
        filename=row["filename"],
        mesh_bytes=row["mesh_bytes"],
        progress=row["progress"],
        stage=row["stage"],
        error=row["error"],
        created_at=row["created_at"],
        started_at=row["started_at"],
        finished_at=row["finished_at"],
        attempts=row["attempts"],
        worker=row["worker"],
        dag_bytes=row["dag_bytes"],
        etag=row["etag"],
    )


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


class SqliteJobState:
    """:class:`JobState` in one SQLite file (WAL), one connection per thread.

    Args:
        path: the database file; created with its tables when missing.
        busy_timeout: seconds to wait for another process's write lock.
    """

    def __init__(self, path: Path, busy_timeout: float = 30.0) -> None:
        self.path = path
        self._busy_timeout = busy_timeout
        self._local = threading.local()
        self._conn().executescript(_SCHEMA)

    def _conn(self) -> sqlite3.Connection:
        conn: sqlite3.Connection | None = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(
                self.path, timeout=self._busy_timeout, isolation_level=None, check_same_thread=True
            )
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=FULL")
            self._local.conn = conn
        return conn

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """A write transaction (``BEGIN IMMEDIATE``): committed on success, else rolled back."""
        db = self._conn()
        db.execute("BEGIN IMMEDIATE")
        try:
            yield db
        except BaseException:
            db.execute("ROLLBACK")
            raise
        db.execute("COMMIT")

    def create(self, job: Job) -> tuple[Job, bool]:
        with self._tx() as db:
            cur = db.execute(
                "INSERT OR IGNORE INTO jobs (id, status, options, filename, mesh_bytes, progress,"
                " stage, created_at, enqueued_at) VALUES (?, ?, ?, ?, ?, 0, 'queued', ?, ?)",
                (
                    job.id,
                    job.status,
                    json.dumps(job.options, sort_keys=True),
                    job.filename,
                    job.mesh_bytes,
                    job.created_at,
                    job.created_at,
                ),
            )
            created = cur.rowcount == 1
            row = db.execute(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE id = ?", (job.id,)).fetchone()
        return _job_of(row), created

    def get(self, job_id: str) -> Job | None:
        row = (
            self._conn()
            .execute(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE id = ?", (job_id,))
            .fetchone()
        )
        return None if row is None else _job_of(row)

    def resubmit(self, job_id: str, from_status: JobStatus) -> bool:
        now = time.time()
        with self._tx() as db:
            cur = db.execute(
                "UPDATE jobs SET status = 'queued', stage = 'queued', progress = 0, error = NULL,"
                " attempts = 0, started_at = NULL, finished_at = NULL, created_at = ?,"
                " enqueued_at = ?, lease_token = NULL, lease_expires = NULL, dag_bytes = NULL,"
                " etag = NULL WHERE id = ? AND status = ?",
                (now, now, job_id, from_status),
            )
            return cur.rowcount == 1

    def claim(self, job_id: str, worker: str, lease_seconds: float) -> Lease | None:
        now = time.time()
        token = uuid.uuid4().hex
        with self._tx() as db:
            cur = db.execute(
                "UPDATE jobs SET status = 'running', stage = 'starting', progress = 0,"
                " attempts = attempts + 1, worker = ?, lease_token = ?, lease_expires = ?,"
                " started_at = ? WHERE id = ? AND status = 'queued'",
                (worker, token, now + lease_seconds, now, job_id),
            )
            if cur.rowcount != 1:
                return None
            (attempt,) = db.execute("SELECT attempts FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return Lease(job_id, token, now + lease_seconds, int(attempt))

    def heartbeat(self, lease: Lease, stage: str, progress: float, lease_seconds: float) -> bool:
        with self._tx() as db:
            cur = db.execute(
                "UPDATE jobs SET stage = ?, progress = ?, lease_expires = ?"
                " WHERE id = ? AND lease_token = ? AND status = 'running'",
                (stage, progress, time.time() + lease_seconds, lease.job_id, lease.token),
            )
            return cur.rowcount == 1

    def complete(self, lease: Lease, dag_bytes: int, etag: str) -> bool:
        with self._tx() as db:
            cur = db.execute(
                "UPDATE jobs SET status = 'done', stage = 'done', progress = 1, finished_at = ?,"
                " lease_token = NULL, lease_expires = NULL, dag_bytes = ?, etag = ?"
                " WHERE id = ? AND lease_token = ? AND status = 'running'",
                (time.time(), dag_bytes, etag, lease.job_id, lease.token),
            )
            return cur.rowcount == 1

    def fail(self, job_id: str, error: str, lease: Lease | None = None) -> bool:
        with self._tx() as db:
            if lease is None:
                cur = db.execute(
                    "UPDATE jobs SET status = 'failed', stage = 'failed', error = ?,"
                    " finished_at = ?, lease_token = NULL, lease_expires = NULL"
                    " WHERE id = ? AND status IN ('queued', 'running')",
                    (error, time.time(), job_id),
                )
            else:
                cur = db.execute(
                    "UPDATE jobs SET status = 'failed', stage = 'failed', error = ?,"
                    " finished_at = ?, lease_token = NULL, lease_expires = NULL"
                    " WHERE id = ? AND lease_token = ? AND status = 'running'",
                    (error, time.time(), job_id, lease.token),
                )
            return cur.rowcount == 1

    def release(self, lease: Lease) -> bool:
        with self._tx() as db:
            cur = db.execute(
                "UPDATE jobs SET status = 'queued', stage = 'queued', progress = 0,"
                " attempts = MAX(attempts - 1, 0), lease_token = NULL, lease_expires = NULL,"
                " started_at = NULL, enqueued_at = ? WHERE id = ? AND lease_token = ?"
                " AND status = 'running'",
                (time.time(), lease.job_id, lease.token),
            )
            return cur.rowcount == 1

    def reap(self, now: float, max_attempts: int) -> Reaped:
        requeued: list[str] = []
        failed: list[str] = []
        with self._tx() as db:
            rows = db.execute(
                "SELECT id, attempts FROM jobs WHERE status = 'running' AND lease_expires < ?",
                (now,),
            ).fetchall()
            for row in rows:
                if row["attempts"] >= max_attempts:
                    db.execute(
                        "UPDATE jobs SET status = 'failed', stage = 'failed', error = ?,"
                        " finished_at = ?, lease_token = NULL, lease_expires = NULL WHERE id = ?",
                        (lost_worker_error(row["attempts"]), now, row["id"]),
                    )
                    failed.append(row["id"])
                else:
                    db.execute(
                        "UPDATE jobs SET status = 'queued', stage = 'queued', progress = 0,"
                        " lease_token = NULL, lease_expires = NULL, enqueued_at = ? WHERE id = ?",
                        (now, row["id"]),
                    )
                    requeued.append(row["id"])
        return Reaped(requeued, failed)

    def stale_queued(self, older_than: float) -> list[str]:
        rows = (
            self._conn()
            .execute(
                "SELECT id FROM jobs WHERE status = 'queued' AND enqueued_at < ?", (older_than,)
            )
            .fetchall()
        )
        return [r["id"] for r in rows]

    def mark_enqueued(self, job_ids: list[str], now: float) -> None:
        with self._tx() as db:
            db.executemany(
                "UPDATE jobs SET enqueued_at = ? WHERE id = ? AND status = 'queued'",
                [(now, i) for i in job_ids],
            )

    def running_ids(self) -> set[str]:
        rows = self._conn().execute("SELECT id FROM jobs WHERE status = 'running'").fetchall()
        return {r["id"] for r in rows}

    def delete(self, job_id: str) -> None:
        with self._tx() as db:
            db.execute("DELETE FROM jobs WHERE id = ? AND status IN ('done', 'failed')", (job_id,))

    def list_done(self, limit: int, cursor: str | None) -> tuple[list[Job], str | None]:
        db = self._conn()
        if cursor is None:
            rows = db.execute(
                f"SELECT {_JOB_COLUMNS} FROM jobs WHERE status = 'done'"
                " ORDER BY finished_at DESC, id DESC LIMIT ?",
                (limit + 1,),
            ).fetchall()
        else:
            at, last = decode_cursor(cursor)
            rows = db.execute(
                f"SELECT {_JOB_COLUMNS} FROM jobs WHERE status = 'done'"
                " AND (finished_at < ? OR (finished_at = ? AND id < ?))"
                " ORDER BY finished_at DESC, id DESC LIMIT ?",
                (at, at, last, limit + 1),
            ).fetchall()
        jobs = [_job_of(r) for r in rows[:limit]]
        more = len(rows) > limit and jobs
        next_cursor = encode_cursor(jobs[-1].finished_at or 0.0, jobs[-1].id) if more else None
        return jobs, next_cursor

    def worker_seen(self, info: WorkerInfo) -> None:
        with self._tx() as db:
            db.execute(
                "INSERT INTO workers (id, host, pid, device, job, seen_at)"
                " VALUES (?, ?, ?, ?, ?, ?)"
                " ON CONFLICT(id) DO UPDATE SET device = excluded.device, job = excluded.job,"
                " seen_at = excluded.seen_at",
                (info.id, info.host, info.pid, info.device, info.job, info.seen_at),
            )

    def worker_gone(self, worker_id: str) -> None:
        with self._tx() as db:
            db.execute("DELETE FROM workers WHERE id = ?", (worker_id,))

    def live_workers(self, since: float) -> list[WorkerInfo]:
        rows = (
            self._conn()
            .execute(
                "SELECT id, host, pid, device, job, seen_at FROM workers WHERE seen_at >= ?",
                (since,),
            )
            .fetchall()
        )
        return [WorkerInfo(**dict(r)) for r in rows]

    def ping(self) -> None:
        self._conn().execute("SELECT 1 FROM jobs LIMIT 1").fetchall()

    def status_counts(self) -> dict[JobStatus, int]:
        counts: dict[JobStatus, int] = {"queued": 0, "running": 0, "done": 0, "failed": 0}
        for status, n in self._conn().execute("SELECT status, COUNT(*) FROM jobs GROUP BY status"):
            counts[status] = int(n)
        return counts

    def observe_build(self, seconds: float, outcome: str) -> None:
        bucket = next(i for i, b in enumerate(BUILD_BUCKETS) if seconds <= b)
        with self._tx() as db:
            row = db.execute(
                "SELECT counts, sum FROM build_durations WHERE outcome = ?", (outcome,)
            ).fetchone()
            counts = json.loads(row["counts"]) if row else [0] * len(BUILD_BUCKETS)
            counts[bucket] += 1
            total = (row["sum"] if row else 0.0) + seconds
            db.execute(
                "INSERT OR REPLACE INTO build_durations (outcome, counts, sum) VALUES (?, ?, ?)",
                (outcome, json.dumps(counts), total),
            )

    def build_durations(self) -> dict[str, BuildDurations]:
        rows = self._conn().execute("SELECT outcome, counts, sum FROM build_durations")
        return {r["outcome"]: BuildDurations(json.loads(r["counts"]), r["sum"]) for r in rows}


class JobQueue:
    """Huey carrying "build job X" messages.

    Args:
        settings: ``queue_url`` unset or ``sqlite:///PATH`` gives ``SqliteHuey`` on
            ``settings.queue_db``; ``redis://`` gives ``RedisHuey`` on that server.
        handler: what a worker does with a message (the job id); the API leaves it unset.
    """

    def __init__(self, settings: Settings, handler: Callable[[str], None] | None = None) -> None:
        from huey import RedisHuey, SqliteHuey

        url = settings.queue_url
        if url and url.startswith(REDIS_SCHEMES):
            # BRPOP waits for a message up to queue_poll_seconds; the consumer then polls again.
            self.huey: Any = RedisHuey(
                name="svdag",
                url=url,
                results=False,
                utc=True,
                blocking=True,
                read_timeout=max(0.1, settings.queue_poll_seconds),
            )
        else:
            self.huey = SqliteHuey(
                name="svdag", filename=str(settings.queue_db), results=False, utc=True, timeout=30
            )
        self._handler = handler
        self._task: Any = self.huey.task(name=TASK_NAME)(self._run)

    def _run(self, job_id: str) -> None:
        if self._handler is None:
            raise RuntimeError("this process has no build handler; run `svdag worker`")
        self._handler(job_id)

    def enqueue(self, job_id: str) -> None:
        """Send one wake-up message for ``job_id``."""
        self._task(job_id)

    def pending_ids(self) -> set[str]:
        """Job ids with a message waiting in the queue (reads the whole queue)."""
        ids: set[str] = set()
        for task in self.huey.pending():
            if task.args:
                ids.add(str(task.args[0]))
        return ids

    def size(self) -> int:
        """Messages waiting."""
        return int(self.huey.pending_count())

    def consumer(self, poll_seconds: float) -> Any:
        """A Huey consumer with one worker thread, polling at most every ``poll_seconds``."""
        return self.huey.create_consumer(
            workers=1,
            worker_type="thread",
            periodic=False,
            initial_delay=min(0.05, poll_seconds),
            backoff=1.5,
            max_delay=poll_seconds,
            check_worker_health=True,
        )


def open_job_state(settings: Settings) -> JobState:
    """The job state named by the settings: Redis for a ``redis://`` queue URL, else SQLite."""
    url = settings.queue_url
    if url and url.startswith(REDIS_SCHEMES):
        from svdag_service.jobs.redis_state import RedisJobState

        return RedisJobState(url)
    return SqliteJobState(settings.jobs_db)

"""The shared job state in one SQLite file: :class:`SqliteJobState` (the default).

One table of jobs (with the lease of a running job in its row), one of their owners
(``owners``: one row per job and API key name, many to many), one of workers and one of
build-duration histograms. Every state change is one ``BEGIN IMMEDIATE``
transaction whose ``UPDATE ... WHERE`` checks the job's status (and the lease token),
so it is atomic against every other process on the machine.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from svdag_service.jobs.models import (
    BUILD_BUCKETS,
    BuildDurations,
    Cancellation,
    Job,
    JobStatus,
    Lease,
    Reaped,
    WorkerInfo,
)
from svdag_service.jobs.state import (
    WORKER_FORGET_SECONDS,
    decode_cursor,
    encode_cursor,
    lost_worker_error,
)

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
CREATE TABLE IF NOT EXISTS owners (
    job_id TEXT NOT NULL,
    owner TEXT NOT NULL,
    PRIMARY KEY (job_id, owner)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS owners_by_owner ON owners (owner, job_id);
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

_OWNED_BY = "id IN (SELECT job_id FROM owners WHERE owner = ?)"
"""The ``WHERE`` term of a job owned by the one parameter."""

_JOB_COLUMNS = (
    "id, status, options, filename, mesh_bytes, progress, stage, error, created_at, "
    "started_at, finished_at, attempts, worker, dag_bytes, etag"
)


def _job_of(row: sqlite3.Row) -> Job:
    return Job(
        id=row["id"],
        status=JobStatus(row["status"]),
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
            self._local.read_only = not self._writable()
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=FULL")
            self._local.conn = conn
        return conn

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """A write transaction (``BEGIN IMMEDIATE``): committed on success, else rolled back.

        A connection that found the database read-only stays so (SQLite decides when it
        opens the file): it is dropped, and the thread's next call opens a fresh one.
        """
        if getattr(self._local, "read_only", False) and self._writable():
            self._drop_connection()  # opened while the data directory was read-only
        db = self._conn()
        try:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")
        except sqlite3.OperationalError as exc:
            if getattr(exc, "sqlite_errorcode", 0) & 0xFF == sqlite3.SQLITE_READONLY:
                self._drop_connection()
            raise

    def _writable(self) -> bool:
        return os.access(self.path, os.W_OK) and os.access(self.path.parent, os.W_OK)

    def _drop_connection(self) -> None:
        conn: sqlite3.Connection | None = getattr(self._local, "conn", None)
        self._local.conn = None
        if conn is not None:
            conn.close()

    def create(self, job: Job) -> tuple[Job, bool]:
        with self._tx() as db:
            cur = db.execute(
                "INSERT OR IGNORE INTO jobs (id, status, options, filename, mesh_bytes, progress,"
                " stage, created_at, enqueued_at) VALUES (?, 'queued', ?, ?, ?, 0, 'queued', ?, ?)",
                (
                    job.id,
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

    def cancel(self, job_id: str) -> Cancellation | None:
        with self._tx() as db:
            row = db.execute("SELECT status FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                return None
            previous = JobStatus(row["status"])
            if previous.active:
                db.execute(
                    "UPDATE jobs SET status = 'cancelled', stage = 'cancelled', finished_at = ?,"
                    " lease_token = NULL, lease_expires = NULL WHERE id = ?",
                    (time.time(), job_id),
                )
            row = db.execute(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return Cancellation(_job_of(row), previous)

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
            cur = db.execute(
                "DELETE FROM jobs WHERE id = ? AND status IN ('done', 'failed', 'cancelled')",
                (job_id,),
            )
            if cur.rowcount == 1:
                db.execute("DELETE FROM owners WHERE job_id = ?", (job_id,))

    def list_done(
        self, limit: int, cursor: str | None, owner: str | None = None
    ) -> tuple[list[Job], str | None]:
        where = ["status = 'done'"]
        params: list[str | float | int] = []
        if owner is not None:
            where.append(_OWNED_BY)
            params.append(owner)
        if cursor is not None:
            at, last = decode_cursor(cursor)
            where.append("(finished_at < ? OR (finished_at = ? AND id < ?))")
            params += [at, at, last]
        rows = (
            self._conn()
            .execute(
                f"SELECT {_JOB_COLUMNS} FROM jobs WHERE {' AND '.join(where)}"
                " ORDER BY finished_at DESC, id DESC LIMIT ?",
                (*params, limit + 1),
            )
            .fetchall()
        )
        jobs = [_job_of(r) for r in rows[:limit]]
        more = len(rows) > limit and jobs
        next_cursor = encode_cursor(jobs[-1].finished_at or 0.0, jobs[-1].id) if more else None
        return jobs, next_cursor

    def add_owner(self, job_id: str, owner: str) -> None:
        with self._tx() as db:
            db.execute(
                "INSERT OR IGNORE INTO owners (job_id, owner) SELECT id, ? FROM jobs WHERE id = ?",
                (owner, job_id),
            )

    def remove_owner(self, job_id: str, owner: str) -> set[str]:
        with self._tx() as db:
            db.execute("DELETE FROM owners WHERE job_id = ? AND owner = ?", (job_id, owner))
            rows = db.execute("SELECT owner FROM owners WHERE job_id = ?", (job_id,)).fetchall()
        return {r["owner"] for r in rows}

    def owners(self, job_id: str) -> set[str]:
        rows = (
            self._conn().execute("SELECT owner FROM owners WHERE job_id = ?", (job_id,)).fetchall()
        )
        return {r["owner"] for r in rows}

    def active_jobs(self, owner: str) -> int:
        (count,) = (
            self._conn()
            .execute(
                "SELECT COUNT(*) FROM owners JOIN jobs ON jobs.id = owners.job_id"
                " WHERE owners.owner = ? AND jobs.status IN ('queued', 'running')",
                (owner,),
            )
            .fetchone()
        )
        return int(count)

    def stored_bytes(self, owner: str) -> int:
        (total,) = (
            self._conn()
            .execute(
                "SELECT COALESCE(SUM(jobs.dag_bytes), 0) FROM owners"
                " JOIN jobs ON jobs.id = owners.job_id"
                " WHERE owners.owner = ? AND jobs.status = 'done'",
                (owner,),
            )
            .fetchone()
        )
        return int(total)

    def worker_seen(self, info: WorkerInfo) -> None:
        with self._tx() as db:
            db.execute(
                "INSERT INTO workers (id, host, pid, device, job, seen_at)"
                " VALUES (?, ?, ?, ?, ?, ?)"
                " ON CONFLICT(id) DO UPDATE SET host = excluded.host, pid = excluded.pid,"
                " device = excluded.device, job = excluded.job, seen_at = excluded.seen_at",
                (info.id, info.host, info.pid, info.device, info.job, info.seen_at),
            )

    def worker_gone(self, worker_id: str) -> None:
        with self._tx() as db:
            db.execute("DELETE FROM workers WHERE id = ?", (worker_id,))

    def live_workers(self, since: float) -> list[WorkerInfo]:
        with self._tx() as db:
            db.execute("DELETE FROM workers WHERE seen_at < ?", (since - WORKER_FORGET_SECONDS,))
            rows = db.execute(
                "SELECT id, host, pid, device, job, seen_at FROM workers WHERE seen_at >= ?",
                (since,),
            ).fetchall()
        return [WorkerInfo(**dict(r)) for r in rows]

    def ping(self) -> None:
        self._conn().execute("SELECT 1 FROM jobs LIMIT 1").fetchall()

    def status_counts(self) -> dict[JobStatus, int]:
        counts = dict.fromkeys(JobStatus, 0)
        for status, n in self._conn().execute("SELECT status, COUNT(*) FROM jobs GROUP BY status"):
            counts[JobStatus(status)] = int(n)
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

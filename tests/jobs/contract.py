"""The contract of :class:`~svdag_service.jobs.state.JobState`, for every backend.

:class:`JobStateContract` holds the tests; a backend's test class inherits it and
provides the ``state`` fixture (an empty job state of its own), as huey runs one
storage test mixin over each of its storages. A test here that passes on one
backend and fails on another is a bug in the second.

Times: ``reap``, ``stale_queued``, ``mark_enqueued`` and ``live_workers`` take the
time from the caller, so the tests move it past leases; the rest read
``time.time()``, frozen by :func:`frozen_clock` where a test needs equal times.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from svdag_service.jobs.models import BUILD_BUCKETS, Job, JobStatus, Lease, WorkerInfo
from svdag_service.jobs.state import (
    WORKER_FORGET_SECONDS,
    BadCursor,
    JobState,
    lost_worker_error,
)

LEASE = 30.0
"""Seconds of the leases the tests take."""

LATER = 10 * LEASE
"""Seconds after which every lease taken by a test has expired."""


def job_id(n: int) -> str:
    """A build id (64 hex digits) numbered ``n``."""
    return f"{n:064x}"


def new_job(n: int = 1, created_at: float | None = None, **fields: object) -> Job:
    """A queued job numbered ``n`` (``fields`` override the others)."""
    base: dict[str, object] = {
        "id": job_id(n),
        "status": JobStatus.QUEUED,
        "options": {"bounds": None, "depth": 6, "type": "obj"},
        "filename": f"mesh{n}.obj",
        "mesh_bytes": 1000 + n,
        "created_at": time.time() if created_at is None else created_at,
    }
    base.update(fields)
    return Job(**base)  # type: ignore[arg-type]


@contextmanager
def frozen_clock(monkeypatch: pytest.MonkeyPatch, at: float) -> Iterator[None]:
    """``time.time()`` returns ``at`` (epoch seconds) inside the block."""
    with monkeypatch.context() as m:
        m.setattr(time, "time", lambda: at)
        yield


def running(state: JobState, n: int = 1, worker: str = "w1") -> Lease:
    """Create job ``n`` and claim it; returns the lease."""
    state.create(new_job(n))
    lease = state.claim(job_id(n), worker, LEASE)
    assert lease is not None
    return lease


def done(state: JobState, n: int = 1) -> Job:
    """Create job ``n``, claim and complete it; returns the job as stored."""
    lease = running(state, n)
    assert state.complete(lease, 100 + n, f"etag{n}")
    stored = state.get(job_id(n))
    assert stored is not None
    return stored


def failed(state: JobState, n: int = 1) -> Job:
    """Create job ``n`` and fail it while queued; returns the job as stored."""
    state.create(new_job(n))
    assert state.fail(job_id(n), "broken mesh")
    stored = state.get(job_id(n))
    assert stored is not None
    return stored


def stored(state: JobState, n: int = 1) -> Job:
    """Job ``n`` as stored (it must exist)."""
    job = state.get(job_id(n))
    assert job is not None
    return job


class CreateContract:
    def test_create_stores_a_queued_job(self, state: JobState) -> None:
        job = new_job(1, created_at=1234.5678901234567)
        created, is_new = state.create(job)
        assert is_new
        assert created == job
        assert state.get(job.id) == job

    def test_create_fields_of_a_new_job(self, state: JobState) -> None:
        created, _ = state.create(new_job(1, filename=None, mesh_bytes=0))
        assert created.status is JobStatus.QUEUED
        assert (created.stage, created.progress, created.attempts) == ("queued", 0.0, 0)
        assert created.filename is None
        assert created.error is None
        assert created.worker is None
        assert created.started_at is None
        assert created.finished_at is None
        assert created.dag_bytes is None
        assert created.etag is None

    def test_create_queues_whatever_the_given_status(self, state: JobState) -> None:
        created, _ = state.create(new_job(1, status=JobStatus.DONE, stage="done", progress=1.0))
        assert (created.status, created.stage, created.progress) == ("queued", "queued", 0.0)
        assert state.status_counts()[JobStatus.QUEUED] == 1
        assert state.stale_queued(time.time() + 1) == [job_id(1)]

    def test_create_keeps_an_existing_job(self, state: JobState) -> None:
        first, _ = state.create(new_job(1, filename="a.obj"))
        lease = state.claim(job_id(1), "w1", LEASE)
        assert lease is not None
        again, is_new = state.create(new_job(1, filename="b.obj", mesh_bytes=5))
        assert not is_new
        assert again.status is JobStatus.RUNNING
        assert again.filename == "a.obj"
        assert again.mesh_bytes == first.mesh_bytes
        assert again.attempts == 1

    def test_get_of_an_unknown_job_is_none(self, state: JobState) -> None:
        assert state.get(job_id(9)) is None


class ClaimContract:
    def test_claim_moves_a_queued_job_to_running(self, state: JobState) -> None:
        state.create(new_job(1))
        before = time.time()
        lease = state.claim(job_id(1), "w1", LEASE)
        assert lease is not None
        assert lease.job_id == job_id(1)
        assert lease.attempt == 1
        assert lease.token
        assert before + LEASE <= lease.expires <= time.time() + LEASE
        job = stored(state)
        assert job.status is JobStatus.RUNNING
        assert (job.stage, job.progress, job.attempts, job.worker) == ("starting", 0.0, 1, "w1")
        assert job.started_at is not None
        assert before <= job.started_at <= time.time()

    def test_claim_takes_queued_jobs_only(self, state: JobState) -> None:
        running(state, 1)
        assert state.claim(job_id(1), "w2", LEASE) is None
        done(state, 2)
        assert state.claim(job_id(2), "w2", LEASE) is None
        failed(state, 3)
        assert state.claim(job_id(3), "w2", LEASE) is None
        assert state.claim(job_id(4), "w2", LEASE) is None
        assert stored(state, 1).worker == "w1"

    def test_leases_have_distinct_tokens(self, state: JobState) -> None:
        first = running(state, 1)
        second = running(state, 2)
        assert first.token != second.token

    def test_attempts_count_claims(self, state: JobState) -> None:
        first = running(state, 1)
        assert state.reap(first.expires + 1, max_attempts=3).requeued == [job_id(1)]
        second = state.claim(job_id(1), "w2", LEASE)
        assert second is not None
        assert second.attempt == 2
        assert second.token != first.token
        assert stored(state).attempts == 2
        assert stored(state).worker == "w2"


class HeartbeatContract:
    def test_heartbeat_records_progress(self, state: JobState) -> None:
        lease = running(state)
        assert state.heartbeat(lease, "voxelize", 0.375, LEASE)
        job = stored(state)
        assert (job.status, job.stage, job.progress) == ("running", "voxelize", 0.375)

    def test_heartbeat_renews_the_lease(self, state: JobState) -> None:
        lease = running(state)
        assert state.heartbeat(lease, "reduce", 0.5, 4 * LEASE)
        reaped = state.reap(lease.expires + 1, max_attempts=3)
        assert reaped.requeued == []
        assert reaped.failed == []
        assert stored(state).status is JobStatus.RUNNING
        assert state.reap(time.time() + 5 * LEASE, max_attempts=3).requeued == [job_id(1)]

    def test_heartbeat_is_refused_once_the_lease_is_lost(self, state: JobState) -> None:
        lease = running(state)
        state.reap(lease.expires + 1, max_attempts=3)
        assert not state.heartbeat(lease, "reduce", 0.5, LEASE)
        newer = state.claim(job_id(1), "w2", LEASE)
        assert newer is not None
        assert not state.heartbeat(lease, "reduce", 0.5, LEASE)
        assert state.heartbeat(newer, "load", 0.1, LEASE)
        assert (stored(state).stage, stored(state).progress) == ("load", 0.1)

    def test_heartbeat_is_refused_after_the_end(self, state: JobState) -> None:
        lease = running(state, 1)
        assert state.complete(lease, 10, "e")
        assert not state.heartbeat(lease, "store", 1.0, LEASE)
        other = running(state, 2)
        assert state.fail(job_id(2), "boom", other)
        assert not state.heartbeat(other, "reduce", 0.5, LEASE)
        assert stored(state, 2).stage == "failed"

    def test_heartbeat_of_an_unknown_job_is_refused(self, state: JobState) -> None:
        assert not state.heartbeat(Lease(job_id(9), "t", time.time() + LEASE, 1), "x", 0, LEASE)


class CompleteContract:
    def test_complete_marks_the_job_done(self, state: JobState) -> None:
        lease = running(state)
        before = time.time()
        assert state.complete(lease, 4096, '"abc"')
        job = stored(state)
        assert job.status is JobStatus.DONE
        assert (job.stage, job.progress, job.dag_bytes, job.etag) == ("done", 1.0, 4096, '"abc"')
        assert job.finished_at is not None
        assert before <= job.finished_at <= time.time()
        assert job.error is None
        assert job.attempts == 1
        assert state.running_ids() == set()

    def test_complete_needs_the_lease(self, state: JobState) -> None:
        lease = running(state)
        state.reap(lease.expires + 1, max_attempts=3)
        assert not state.complete(lease, 10, "e")
        assert stored(state).status is JobStatus.QUEUED
        newer = state.claim(job_id(1), "w2", LEASE)
        assert newer is not None
        assert not state.complete(lease, 10, "e")
        assert state.complete(newer, 20, "f")
        assert not state.complete(newer, 30, "g")
        assert (stored(state).dag_bytes, stored(state).etag) == (20, "f")


class FailContract:
    def test_fail_a_queued_job(self, state: JobState) -> None:
        state.create(new_job(1))
        before = time.time()
        assert state.fail(job_id(1), "the mesh has no triangles")
        job = stored(state)
        assert job.status is JobStatus.FAILED
        assert (job.stage, job.error) == ("failed", "the mesh has no triangles")
        assert job.finished_at is not None
        assert before <= job.finished_at <= time.time()
        assert state.stale_queued(time.time() + 1) == []

    def test_fail_a_running_job_without_its_lease(self, state: JobState) -> None:
        lease = running(state)
        assert state.fail(job_id(1), "stopped")
        assert stored(state).status is JobStatus.FAILED
        assert not state.heartbeat(lease, "reduce", 0.5, LEASE)
        assert not state.complete(lease, 10, "e")
        assert state.running_ids() == set()

    def test_fail_under_a_lease(self, state: JobState) -> None:
        lease = running(state)
        assert state.fail(job_id(1), "out of memory", lease)
        assert stored(state).error == "out of memory"
        assert not state.fail(job_id(1), "again", lease)
        assert stored(state).error == "out of memory"

    def test_fail_needs_the_lease_given(self, state: JobState) -> None:
        lease = running(state)
        state.reap(lease.expires + 1, max_attempts=3)
        assert not state.fail(job_id(1), "late", lease)
        assert stored(state).status is JobStatus.QUEUED
        state.create(new_job(2))
        assert not state.fail(job_id(2), "queued, not leased", lease)
        assert stored(state, 2).status is JobStatus.QUEUED

    def test_fail_leaves_finished_jobs(self, state: JobState) -> None:
        finished = done(state, 1)
        assert not state.fail(job_id(1), "late")
        assert stored(state, 1) == finished
        first = failed(state, 2)
        assert not state.fail(job_id(2), "other")
        assert stored(state, 2) == first
        assert not state.fail(job_id(9), "unknown")


class ReleaseContract:
    def test_release_gives_the_job_back(self, state: JobState) -> None:
        lease = running(state)
        assert state.heartbeat(lease, "voxelize", 0.4, LEASE)
        assert state.release(lease)
        job = stored(state)
        assert job.status is JobStatus.QUEUED
        assert (job.stage, job.progress, job.attempts, job.started_at) == ("queued", 0, 0, None)
        assert not state.heartbeat(lease, "voxelize", 0.5, LEASE)
        again = state.claim(job_id(1), "w2", LEASE)
        assert again is not None
        assert again.attempt == 1

    def test_release_needs_the_lease(self, state: JobState) -> None:
        lease = running(state)
        assert state.release(lease)
        assert not state.release(lease)
        state.claim(job_id(1), "w2", LEASE)
        assert not state.release(lease)
        assert stored(state).status is JobStatus.RUNNING
        assert stored(state).worker == "w2"

    def test_release_restarts_the_wait_for_a_message(self, state: JobState) -> None:
        state.create(new_job(1, created_at=time.time() - 100))
        lease = state.claim(job_id(1), "w1", LEASE)
        assert lease is not None
        released_at = time.time()
        assert state.release(lease)
        assert state.stale_queued(released_at - 1) == []
        assert state.stale_queued(time.time() + 1) == [job_id(1)]


class ReapContract:
    def test_reap_requeues_expired_leases(self, state: JobState) -> None:
        lease = running(state, 1)
        live = running(state, 2)
        state.heartbeat(live, "reduce", 0.5, 4 * LEASE)
        state.heartbeat(lease, "reduce", 0.5, LEASE)
        now = time.time() + 2 * LEASE
        reaped = state.reap(now, max_attempts=3)
        assert reaped.requeued == [job_id(1)]
        assert reaped.failed == []
        job = stored(state, 1)
        assert (job.status, job.stage, job.progress, job.attempts) == ("queued", "queued", 0, 1)
        assert job.error is None
        assert job.finished_at is None
        assert state.running_ids() == {job_id(2)}
        assert state.stale_queued(now) == []
        assert state.stale_queued(now + 1) == [job_id(1)]

    def test_reap_leaves_unexpired_leases(self, state: JobState) -> None:
        lease = running(state)
        reaped = state.reap(lease.expires - 1, max_attempts=3)
        assert reaped.requeued == []
        assert reaped.failed == []
        assert state.heartbeat(lease, "load", 0.1, LEASE)

    def test_reap_gives_up_after_max_attempts(self, state: JobState) -> None:
        running(state)
        for attempt in (1, 2):
            now = time.time() + LATER
            reaped = state.reap(now, max_attempts=3)
            assert reaped.requeued == [job_id(1)], attempt
            lease = state.claim(job_id(1), "w1", LEASE)
            assert lease is not None
            assert lease.attempt == attempt + 1
        assert lease is not None
        now = time.time() + LATER
        reaped = state.reap(now, max_attempts=3)
        assert reaped.requeued == []
        assert reaped.failed == [job_id(1)]
        job = stored(state)
        assert job.status is JobStatus.FAILED
        assert job.stage == "failed"
        assert job.error == lost_worker_error(3)
        assert job.finished_at == now
        assert state.claim(job_id(1), "w1", LEASE) is None
        assert not state.heartbeat(lease, "reduce", 0.5, LEASE)

    def test_reap_fails_jobs_past_a_lower_max_attempts(self, state: JobState) -> None:
        running(state, 1)
        lease = running(state, 2)
        state.release(lease)
        reaped = state.reap(time.time() + LATER, max_attempts=1)
        assert reaped.failed == [job_id(1)]
        assert reaped.requeued == []
        assert stored(state, 1).error == lost_worker_error(1)
        assert stored(state, 2).status is JobStatus.QUEUED

    def test_reap_touches_running_jobs_only(self, state: JobState) -> None:
        state.create(new_job(1))
        finished = done(state, 2)
        given_up = failed(state, 3)
        reaped = state.reap(time.time() + LATER, max_attempts=1)
        assert reaped.requeued == []
        assert reaped.failed == []
        assert stored(state, 1).status is JobStatus.QUEUED
        assert stored(state, 2) == finished
        assert stored(state, 3) == given_up

    def test_reap_reports_many_jobs(self, state: JobState) -> None:
        for n in range(1, 6):
            running(state, n)
        reaped = state.reap(time.time() + LATER, max_attempts=3)
        assert sorted(reaped.requeued) == [job_id(n) for n in range(1, 6)]
        assert state.running_ids() == set()


class ResubmitContract:
    def test_resubmit_a_failed_job(self, state: JobState) -> None:
        lease = running(state)
        state.fail(job_id(1), "out of memory", lease)
        before = time.time()
        assert state.resubmit(job_id(1), JobStatus.FAILED)
        job = stored(state)
        assert job.status is JobStatus.QUEUED
        assert (job.stage, job.progress, job.attempts, job.error) == ("queued", 0, 0, None)
        assert job.started_at is None
        assert job.finished_at is None
        assert before <= job.created_at <= time.time()
        assert state.stale_queued(job.created_at) == []
        assert state.stale_queued(time.time() + 1) == [job_id(1)]
        again = state.claim(job_id(1), "w2", LEASE)
        assert again is not None
        assert again.attempt == 1

    def test_resubmit_a_done_job(self, state: JobState) -> None:
        done(state)
        assert state.resubmit(job_id(1), JobStatus.DONE)
        job = stored(state)
        assert job.status is JobStatus.QUEUED
        assert job.dag_bytes is None
        assert job.etag is None
        assert state.list_done(10, None) == ([], None)
        assert state.status_counts()[JobStatus.DONE] == 0

    def test_resubmit_checks_the_status(self, state: JobState) -> None:
        first = failed(state)
        assert not state.resubmit(job_id(1), JobStatus.DONE)
        assert stored(state) == first
        assert not state.resubmit(job_id(9), JobStatus.FAILED)
        assert state.get(job_id(9)) is None

    def test_resubmit_keeps_the_options(self, state: JobState) -> None:
        first = failed(state)
        state.resubmit(job_id(1), JobStatus.FAILED)
        job = stored(state)
        assert (job.options, job.filename, job.mesh_bytes) == (
            first.options,
            first.filename,
            first.mesh_bytes,
        )


class QueuedContract:
    def test_stale_queued_by_enqueue_time(self, state: JobState) -> None:
        now = time.time()
        state.create(new_job(1, created_at=now - 100))
        state.create(new_job(2, created_at=now - 10))
        state.create(new_job(3, created_at=now - 200))
        state.claim(job_id(3), "w1", LEASE)
        assert state.stale_queued(now - 50) == [job_id(1)]
        assert sorted(state.stale_queued(now)) == [job_id(1), job_id(2)]
        assert state.stale_queued(now - 100) == []

    def test_mark_enqueued_restarts_the_wait(self, state: JobState) -> None:
        now = time.time()
        state.create(new_job(1, created_at=now - 100))
        state.create(new_job(2, created_at=now - 100))
        state.mark_enqueued([job_id(1)], now)
        assert state.stale_queued(now) == [job_id(2)]
        assert sorted(state.stale_queued(now + 1)) == [job_id(1), job_id(2)]
        state.mark_enqueued([], now)
        assert sorted(state.stale_queued(now + 1)) == [job_id(1), job_id(2)]

    def test_mark_enqueued_leaves_other_jobs(self, state: JobState) -> None:
        now = time.time()
        lease = running(state, 1)
        done(state, 2)
        state.mark_enqueued([job_id(1), job_id(2), job_id(9)], now + 1000)
        assert state.get(job_id(9)) is None
        assert state.running_ids() == {job_id(1)}
        assert state.status_counts()[JobStatus.DONE] == 1
        assert state.release(lease)
        assert state.stale_queued(time.time() + 1) == [job_id(1)]

    def test_running_ids(self, state: JobState) -> None:
        assert state.running_ids() == set()
        running(state, 1)
        running(state, 2)
        state.create(new_job(3))
        done(state, 4)
        assert state.running_ids() == {job_id(1), job_id(2)}


class DeleteContract:
    def test_delete_finished_jobs(self, state: JobState) -> None:
        done(state, 1)
        failed(state, 2)
        state.delete(job_id(1))
        state.delete(job_id(2))
        assert state.get(job_id(1)) is None
        assert state.get(job_id(2)) is None
        assert state.status_counts()[JobStatus.DONE] == 0
        assert state.status_counts()[JobStatus.FAILED] == 0
        assert state.list_done(10, None) == ([], None)
        created, is_new = state.create(new_job(1))
        assert is_new
        assert created.status is JobStatus.QUEUED

    def test_delete_leaves_unfinished_jobs(self, state: JobState) -> None:
        state.create(new_job(1))
        lease = running(state, 2)
        state.delete(job_id(1))
        state.delete(job_id(2))
        state.delete(job_id(9))
        assert stored(state, 1).status is JobStatus.QUEUED
        assert stored(state, 2).status is JobStatus.RUNNING
        assert state.heartbeat(lease, "load", 0.1, LEASE)


def finish_at(state: JobState, monkeypatch: pytest.MonkeyPatch, n: int, at: float) -> None:
    """Create job ``n``, claim it and complete it (``dag_bytes`` ``n``) at ``at``."""
    lease = running(state, n)
    with frozen_clock(monkeypatch, at):
        assert state.complete(lease, n, f"e{n}")


def done_pages(state: JobState, limit: int, owner: str | None = None) -> list[list[str]]:
    """The ids of every page of :meth:`JobState.list_done` (of ``owner``'s jobs if given)."""
    pages: list[list[str]] = []
    cursor: str | None = None
    while True:
        jobs, cursor = state.list_done(limit, cursor, owner)
        pages.append([j.id for j in jobs])
        assert all(j.status is JobStatus.DONE for j in jobs)
        if cursor is None:
            return pages
        assert len(pages) < 50


class ListDoneContract:
    def test_list_done_newest_first(self, state: JobState, monkeypatch: pytest.MonkeyPatch) -> None:
        for n, at in ((1, 1000.5), (2, 3000.25), (3, 2000.125)):
            finish_at(state, monkeypatch, n, at)
        state.create(new_job(4))
        failed(state, 5)
        running(state, 6)
        jobs, cursor = state.list_done(10, None)
        assert [j.id for j in jobs] == [job_id(2), job_id(3), job_id(1)]
        assert cursor is None
        assert [j.finished_at for j in jobs] == [3000.25, 2000.125, 1000.5]
        assert jobs[0] == stored(state, 2)

    def test_list_done_pages(self, state: JobState, monkeypatch: pytest.MonkeyPatch) -> None:
        for n in range(1, 8):
            finish_at(state, monkeypatch, n, 1000.0 + n)
        newest_first = [job_id(n) for n in range(7, 0, -1)]
        assert done_pages(state, 3) == [newest_first[:3], newest_first[3:6], newest_first[6:]]
        assert done_pages(state, 7) == [newest_first]
        assert done_pages(state, 1) == [[i] for i in newest_first]

    def test_list_done_ties_in_finished_at(
        self, state: JobState, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        times = {1: 500.0, 2: 700.0, 3: 700.0, 4: 700.0, 5: 700.0, 6: 300.0, 7: 700.0}
        for n, at in times.items():
            finish_at(state, monkeypatch, n, at)
        expect = sorted(times, key=lambda n: (times[n], job_id(n)), reverse=True)
        order = [job_id(n) for n in expect]
        for limit in (1, 2, 3, 4, 6, 10):
            pages = done_pages(state, limit)
            assert [i for page in pages for i in page] == order, limit
            assert all(len(page) == limit for page in pages[:-1]), limit

    def test_list_done_cursor_after_a_deleted_job(
        self, state: JobState, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        for n in range(1, 5):
            finish_at(state, monkeypatch, n, 100.0)
        first, cursor = state.list_done(2, None)
        assert [j.id for j in first] == [job_id(4), job_id(3)]
        assert cursor is not None
        state.delete(job_id(3))
        rest, end = state.list_done(2, cursor)
        assert [j.id for j in rest] == [job_id(2), job_id(1)]
        assert end is None

    def test_list_done_empty_and_bad_cursor(self, state: JobState) -> None:
        assert state.list_done(5, None) == ([], None)
        for bad in ("not-a-cursor", "WzEsMiwzXQ", "e30"):
            with pytest.raises(BadCursor):
                state.list_done(5, bad)


def _worker(worker_id: str, seen_at: float, **fields: object) -> WorkerInfo:
    base: dict[str, object] = {
        "id": worker_id,
        "host": "host-a",
        "pid": 4321,
        "device": "pthread-cpu",
        "job": None,
        "seen_at": seen_at,
    }
    base.update(fields)
    return WorkerInfo(**base)  # type: ignore[arg-type]


class WorkersContract:
    def test_live_workers_seen_since(self, state: JobState) -> None:
        now = time.time()
        a = _worker("a", now - 5, job=job_id(1))
        b = _worker("b", now - 50, device=None)
        state.worker_seen(a)
        state.worker_seen(b)
        assert state.live_workers(now - 10) == [a]
        assert sorted(state.live_workers(now - 50), key=lambda w: w.id) == [a, b]
        assert state.live_workers(now) == []

    def test_worker_seen_again_replaces_its_record(self, state: JobState) -> None:
        now = time.time()
        state.worker_seen(_worker("a", now - 20))
        later = _worker("a", now, host="host-b", pid=99, device="gpu", job=job_id(2))
        state.worker_seen(later)
        assert state.live_workers(now - 100) == [later]

    def test_worker_gone(self, state: JobState) -> None:
        now = time.time()
        state.worker_seen(_worker("a", now))
        state.worker_seen(_worker("b", now))
        state.worker_gone("a")
        state.worker_gone("nobody")
        assert [w.id for w in state.live_workers(0.0)] == ["b"]

    def test_long_silent_workers_are_forgotten(self, state: JobState) -> None:
        now = time.time()
        state.worker_seen(_worker("old", now - WORKER_FORGET_SECONDS - 100))
        state.worker_seen(_worker("quiet", now - 200))
        assert [w.id for w in state.live_workers(now - 10)] == []
        assert [w.id for w in state.live_workers(0.0)] == ["quiet"]


class MetricsContract:
    def test_ping(self, state: JobState) -> None:
        state.ping()

    def test_status_counts(self, state: JobState) -> None:
        assert state.status_counts() == dict.fromkeys(JobStatus, 0)
        state.create(new_job(1))
        state.create(new_job(2))
        running(state, 3)
        done(state, 4)
        failed(state, 5)
        failed(state, 6)
        counts = state.status_counts()
        assert list(counts) == list(JobStatus)
        assert counts == {
            JobStatus.QUEUED: 2,
            JobStatus.RUNNING: 1,
            JobStatus.DONE: 1,
            JobStatus.FAILED: 2,
            JobStatus.CANCELLED: 0,
        }

    def test_build_durations_start_empty(self, state: JobState) -> None:
        assert state.build_durations() == {}

    def test_observe_build_buckets(self, state: JobState) -> None:
        for seconds in (0.1, 0.25, 0.3, 7.0, 10_000.0):
            state.observe_build(seconds, "done")
        state.observe_build(2.0, "timeout")
        durations = state.build_durations()
        assert set(durations) == {"done", "timeout"}
        expect = [0] * len(BUILD_BUCKETS)
        for bucket in (0, 0, 1, BUILD_BUCKETS.index(10), len(BUILD_BUCKETS) - 1):
            expect[bucket] += 1
        assert durations["done"].counts == expect
        assert durations["done"].count == 5
        assert durations["done"].sum == pytest.approx(10_007.65, rel=1e-12)
        timeout = durations["timeout"]
        assert timeout.count == 1
        assert timeout.sum == pytest.approx(2.0)
        assert timeout.counts[BUILD_BUCKETS.index(2.5)] == 1
        assert math.isinf(BUILD_BUCKETS[-1])


def cancelled(state: JobState, n: int = 1) -> Job:
    """Create job ``n`` and cancel it while queued; returns the job as stored."""
    state.create(new_job(n))
    outcome = state.cancel(job_id(n))
    assert outcome is not None
    assert outcome.changed
    return outcome.job


class CancelContract:
    def test_cancel_a_queued_job(self, state: JobState) -> None:
        state.create(new_job(1, created_at=time.time() - 100))
        before = time.time()
        outcome = state.cancel(job_id(1))
        assert outcome is not None
        assert outcome.changed
        assert outcome.previous is JobStatus.QUEUED
        job = outcome.job
        assert job == stored(state)
        assert (job.status, job.stage, job.error) == (JobStatus.CANCELLED, "cancelled", None)
        assert job.finished_at is not None
        assert before <= job.finished_at <= time.time()
        assert state.claim(job_id(1), "w1", LEASE) is None
        assert state.stale_queued(time.time() + 1) == []

    def test_cancel_a_running_job_voids_its_lease(self, state: JobState) -> None:
        lease = running(state)
        assert state.heartbeat(lease, "voxelize", 0.25, LEASE)
        outcome = state.cancel(job_id(1))
        assert outcome is not None
        assert outcome.changed
        assert outcome.previous is JobStatus.RUNNING
        assert outcome.job.status is JobStatus.CANCELLED
        assert outcome.job.attempts == 1
        assert state.running_ids() == set()
        assert not state.heartbeat(lease, "reduce", 0.5, LEASE)
        assert not state.complete(lease, 10, "e")
        assert not state.fail(job_id(1), "late", lease)
        assert not state.release(lease)
        assert stored(state) == outcome.job

    def test_reap_never_resurrects_a_cancelled_job(self, state: JobState) -> None:
        lease = running(state, 1)
        running(state, 2)
        state.cancel(job_id(1))
        reaped = state.reap(lease.expires + LATER, max_attempts=1)
        assert reaped.requeued == []
        assert reaped.failed == [job_id(2)]
        reaped = state.reap(lease.expires + LATER, max_attempts=3)
        assert reaped.requeued == []
        assert reaped.failed == []
        assert stored(state, 1).status is JobStatus.CANCELLED
        assert stored(state, 1).error is None

    def test_cancel_leaves_finished_jobs(self, state: JobState) -> None:
        jobs = {
            JobStatus.DONE: done(state, 1),
            JobStatus.FAILED: failed(state, 2),
            JobStatus.CANCELLED: cancelled(state, 3),
        }
        for status, job in jobs.items():
            outcome = state.cancel(job.id)
            assert outcome is not None, status
            assert not outcome.changed
            assert outcome.previous is status
            assert outcome.job == job == stored(state, int(job.id, 16))
        assert state.list_done(10, None)[0] == [jobs[JobStatus.DONE]]

    def test_cancel_of_an_unknown_job_is_none(self, state: JobState) -> None:
        assert state.cancel(job_id(9)) is None
        assert state.get(job_id(9)) is None
        assert state.status_counts() == dict.fromkeys(JobStatus, 0)

    def test_a_cancelled_job_is_submitted_again_as_a_failed_one(self, state: JobState) -> None:
        for n, status in ((1, JobStatus.CANCELLED), (2, JobStatus.FAILED)):
            first = cancelled(state, n) if status is JobStatus.CANCELLED else failed(state, n)
            again, is_new = state.create(new_job(n))
            assert not is_new
            assert again == first
            assert not state.resubmit(job_id(n), JobStatus.DONE)
            assert state.resubmit(job_id(n), status)
            job = stored(state, n)
            assert (job.status, job.stage, job.attempts) == ("queued", "queued", 0)
            assert job.finished_at is None
            assert job.error is None
            lease = state.claim(job_id(n), "w1", LEASE)
            assert lease is not None
            assert lease.attempt == 1

    def test_fail_and_mark_enqueued_leave_a_cancelled_job(self, state: JobState) -> None:
        job = cancelled(state)
        assert not state.fail(job_id(1), "late")
        state.mark_enqueued([job_id(1)], time.time())
        assert stored(state) == job
        assert state.stale_queued(time.time() + 1) == []

    def test_delete_a_cancelled_job(self, state: JobState) -> None:
        cancelled(state)
        state.delete(job_id(1))
        assert state.get(job_id(1)) is None
        assert state.status_counts()[JobStatus.CANCELLED] == 0

    def test_status_counts_cancelled(self, state: JobState) -> None:
        cancelled(state, 1)
        running(state, 2)
        state.cancel(job_id(2))
        state.create(new_job(3))
        counts = state.status_counts()
        assert counts[JobStatus.CANCELLED] == 2
        assert counts[JobStatus.QUEUED] == 1
        assert counts[JobStatus.RUNNING] == 0


def owned(state: JobState, n: int, *owners: str) -> None:
    """Record each of ``owners`` as an owner of job ``n``."""
    for owner in owners:
        state.add_owner(job_id(n), owner)


class OwnersContract:
    def test_add_and_remove_owners(self, state: JobState) -> None:
        state.create(new_job(1))
        assert state.owners(job_id(1)) == set()
        owned(state, 1, "alice", "alice", "bob")
        assert state.owners(job_id(1)) == {"alice", "bob"}
        assert state.remove_owner(job_id(1), "alice") == {"bob"}
        assert state.remove_owner(job_id(1), "alice") == {"bob"}
        assert state.owners(job_id(1)) == {"bob"}
        assert state.remove_owner(job_id(1), "bob") == set()
        assert state.owners(job_id(1)) == set()
        assert stored(state).status is JobStatus.QUEUED

    def test_owners_are_per_job(self, state: JobState) -> None:
        state.create(new_job(1))
        state.create(new_job(2))
        owned(state, 1, "alice")
        owned(state, 2, "bob")
        assert state.remove_owner(job_id(2), "alice") == {"bob"}
        assert state.owners(job_id(1)) == {"alice"}
        assert state.active_jobs("alice") == 1
        assert state.active_jobs("bob") == 1

    def test_add_owner_of_an_unknown_job_records_nothing(self, state: JobState) -> None:
        state.add_owner(job_id(9), "alice")
        assert state.owners(job_id(9)) == set()
        assert state.remove_owner(job_id(9), "alice") == set()
        assert state.active_jobs("alice") == 0
        state.create(new_job(9))
        assert state.owners(job_id(9)) == set()
        assert state.active_jobs("alice") == 0

    def test_active_jobs_by_status(self, state: JobState) -> None:
        state.create(new_job(1))
        running(state, 2)
        done(state, 3)
        failed(state, 4)
        cancelled(state, 5)
        running(state, 6)
        state.cancel(job_id(6))
        state.create(new_job(7))
        for n in range(1, 7):
            owned(state, n, "alice")
        owned(state, 7, "bob")
        assert state.active_jobs("alice") == 2
        assert state.active_jobs("bob") == 1
        assert state.active_jobs("carol") == 0

    def test_active_jobs_follow_the_job(self, state: JobState) -> None:
        state.create(new_job(1))
        owned(state, 1, "alice")
        assert state.active_jobs("alice") == 1
        lease = state.claim(job_id(1), "w1", LEASE)
        assert lease is not None
        assert state.active_jobs("alice") == 1
        assert state.reap(time.time() + LATER, 3).requeued == [job_id(1)]
        assert state.active_jobs("alice") == 1
        lease = state.claim(job_id(1), "w1", LEASE)
        assert lease is not None
        assert state.complete(lease, 10, "e1")
        assert state.active_jobs("alice") == 0
        assert state.resubmit(job_id(1), JobStatus.DONE)
        assert state.active_jobs("alice") == 1
        assert state.fail(job_id(1), "broken mesh")
        assert state.active_jobs("alice") == 0
        assert state.resubmit(job_id(1), JobStatus.FAILED)
        assert state.active_jobs("alice") == 1
        state.cancel(job_id(1))
        assert state.active_jobs("alice") == 0
        assert state.owners(job_id(1)) == {"alice"}

    def test_two_owners_of_one_job(self, state: JobState) -> None:
        running(state, 1)
        owned(state, 1, "alice", "bob")
        assert state.active_jobs("alice") == 1
        assert state.active_jobs("bob") == 1
        assert state.remove_owner(job_id(1), "alice") == {"bob"}
        assert state.active_jobs("alice") == 0
        assert state.active_jobs("bob") == 1
        done(state, 2)
        owned(state, 2, "alice", "bob")
        assert state.stored_bytes("alice") == 102
        assert state.stored_bytes("bob") == 102

    def test_stored_bytes_of_done_jobs_only(self, state: JobState) -> None:
        done(state, 1)
        done(state, 2)
        running(state, 3)
        failed(state, 4)
        cancelled(state, 5)
        state.create(new_job(6))
        done(state, 7)
        for n in range(1, 7):
            owned(state, n, "alice")
        owned(state, 7, "bob")
        assert state.stored_bytes("alice") == 101 + 102
        assert state.stored_bytes("bob") == 107
        assert state.stored_bytes("carol") == 0

    def test_stored_bytes_change_with_the_jobs(self, state: JobState) -> None:
        for n in (1, 2, 3):
            done(state, n)
            owned(state, n, "alice")
        assert state.stored_bytes("alice") == 101 + 102 + 103
        state.delete(job_id(1))
        assert state.stored_bytes("alice") == 102 + 103
        assert state.resubmit(job_id(2), JobStatus.DONE)
        assert state.stored_bytes("alice") == 103
        assert state.remove_owner(job_id(3), "alice") == set()
        assert state.stored_bytes("alice") == 0

    def test_delete_forgets_the_owners(self, state: JobState) -> None:
        done(state, 1)
        failed(state, 2)
        running(state, 3)
        for n in (1, 2, 3):
            owned(state, n, "alice", "bob")
        for n in (1, 2, 3):
            state.delete(job_id(n))
        assert state.owners(job_id(1)) == set()
        assert state.owners(job_id(2)) == set()
        assert state.owners(job_id(3)) == {"alice", "bob"}
        assert state.stored_bytes("alice") == 0
        assert state.active_jobs("bob") == 1
        assert state.list_done(10, None, "alice") == ([], None)
        state.create(new_job(1))
        assert state.owners(job_id(1)) == set()
        assert state.active_jobs("alice") == 1
        owned(state, 1, "bob")
        assert state.owners(job_id(1)) == {"bob"}
        assert state.active_jobs("bob") == 2

    def test_list_done_of_an_owner(self, state: JobState, monkeypatch: pytest.MonkeyPatch) -> None:
        for n, at in ((1, 1000.5), (2, 3000.25), (3, 2000.125), (4, 4000.0)):
            finish_at(state, monkeypatch, n, at)
        state.create(new_job(5))
        failed(state, 6)
        for n in (1, 2, 3, 5, 6):
            owned(state, n, "alice")
        owned(state, 2, "bob")
        owned(state, 4, "bob")
        jobs, cursor = state.list_done(10, None, "alice")
        assert [j.id for j in jobs] == [job_id(2), job_id(3), job_id(1)]
        assert cursor is None
        assert jobs[0] == stored(state, 2)
        assert done_pages(state, 10, "bob") == [[job_id(4), job_id(2)]]
        assert state.list_done(10, None, "carol") == ([], None)
        assert len(state.list_done(10, None)[0]) == 4

    def test_list_done_of_an_owner_pages_through_ties(
        self, state: JobState, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        times = {n: 700.0 if n % 3 else 500.0 + n for n in range(1, 13)}
        for n, at in times.items():
            finish_at(state, monkeypatch, n, at)
        mine = [n for n in times if n % 4 != 1]
        for n in mine:
            owned(state, n, "alice")
        owned(state, 1, "bob")
        expect = sorted(mine, key=lambda n: (times[n], job_id(n)), reverse=True)
        order = [job_id(n) for n in expect]
        for limit in (1, 2, 3, 4, 5, 9, 20):
            pages = done_pages(state, limit, "alice")
            assert [i for page in pages for i in page] == order, limit
            assert all(len(page) == limit for page in pages[:-1]), limit

    def test_list_done_of_an_owner_after_a_change(
        self, state: JobState, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        for n in range(1, 7):
            finish_at(state, monkeypatch, n, 100.0)
            owned(state, n, "alice")
        first, cursor = state.list_done(2, None, "alice")
        assert [j.id for j in first] == [job_id(6), job_id(5)]
        assert cursor is not None
        state.delete(job_id(4))
        assert state.remove_owner(job_id(3), "alice") == set()
        rest, end = state.list_done(2, cursor, "alice")
        assert [j.id for j in rest] == [job_id(2), job_id(1)]
        assert end is None

    def test_list_done_of_an_owner_bad_cursor(self, state: JobState) -> None:
        with pytest.raises(BadCursor):
            state.list_done(5, "not-a-cursor", "alice")


class JobStateContract(
    CreateContract,
    ClaimContract,
    HeartbeatContract,
    CompleteContract,
    FailContract,
    ReleaseContract,
    ReapContract,
    ResubmitContract,
    QueuedContract,
    DeleteContract,
    ListDoneContract,
    WorkersContract,
    MetricsContract,
    CancelContract,
    OwnersContract,
):
    """Every test of the contract; a backend's class adds the ``state`` fixture."""

"""The job-state contract (:mod:`tests.jobs.contract`) on each backend.

SQLite on a temporary file; Redis on a flushed database of the session's
``redis-server`` (``tests/conftest.py``; skipped where none can be started).
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from svdag_service.jobs.redis_state import RedisJobState
from svdag_service.jobs.sqlite_state import SqliteJobState
from tests.jobs.contract import JobStateContract, job_id, new_job


class TestSqliteJobState(JobStateContract):
    @pytest.fixture
    def state(self, tmp_path: Path) -> SqliteJobState:
        return SqliteJobState(tmp_path / "jobs.db")


class TestRedisJobState(JobStateContract):
    @pytest.fixture
    def state(self, redis_url: str) -> RedisJobState:
        return RedisJobState(redis_url)


def test_sqlite_database_without_owners_table(tmp_path: Path) -> None:
    """A database written before jobs had owners opens with its jobs, and takes owners."""
    path = tmp_path / "jobs.db"
    old = SqliteJobState(path)
    old.create(new_job(1))
    with sqlite3.connect(path) as db:
        db.execute("DROP TABLE owners")
    state = SqliteJobState(path)
    assert state.get(job_id(1)) is not None
    assert state.owners(job_id(1)) == set()
    state.add_owner(job_id(1), "alice")
    assert state.owners(job_id(1)) == {"alice"}
    assert state.active_jobs("alice") == 1

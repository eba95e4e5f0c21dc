"""The job-state contract (:mod:`tests.jobs.contract`) on each backend.

SQLite on a temporary file; Redis on a flushed database of the session's
``redis-server`` (``tests/conftest.py``; skipped where none can be started).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from svdag_service.jobs.redis_state import RedisJobState
from svdag_service.jobs.sqlite_state import SqliteJobState
from tests.jobs.contract import JobStateContract


class TestSqliteJobState(JobStateContract):
    @pytest.fixture
    def state(self, tmp_path: Path) -> SqliteJobState:
        return SqliteJobState(tmp_path / "jobs.db")


class TestRedisJobState(JobStateContract):
    @pytest.fixture
    def state(self, redis_url: str) -> RedisJobState:
        return RedisJobState(redis_url)

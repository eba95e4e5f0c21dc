"""Opening the job state the settings name (SQLite or Redis)."""

from __future__ import annotations

from svdag_service.jobs.redis_state import RedisJobState
from svdag_service.jobs.sqlite_state import SqliteJobState
from svdag_service.jobs.state import REDIS_SCHEMES, JobState
from svdag_service.settings import Settings


def open_job_state(settings: Settings) -> JobState:
    """The job state named by the settings: Redis for a ``redis://`` queue URL, else SQLite."""
    url = settings.queue_url
    if url and url.startswith(REDIS_SCHEMES):
        return RedisJobState(url)
    return SqliteJobState(settings.jobs_db)

"""The job queue: Huey carrying "build job X" wake-up messages.

``SqliteHuey`` on the data directory's queue file, or ``RedisHuey`` when
``SVDAG_QUEUE_URL`` is ``redis://``. A message only wakes a worker: the job state
(:mod:`svdag_service.jobs.state`) decides whether the job is still to be built.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from svdag_service.jobs.state import REDIS_SCHEMES
from svdag_service.settings import Settings

TASK_NAME = "svdag.build"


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

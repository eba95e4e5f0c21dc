"""What the operations work on: the settings, the job state, the queue and the store."""

from __future__ import annotations

from typing import Protocol

from svdag_service.jobs.huey_queue import JobQueue
from svdag_service.jobs.state import JobState
from svdag_service.settings import Settings
from svdag_service.storage.store import DagStore


class Backend(Protocol):
    """One process's handles (the API's ``Services`` is one)."""

    @property
    def settings(self) -> Settings: ...

    @property
    def state(self) -> JobState: ...

    @property
    def queue(self) -> JobQueue: ...

    @property
    def store(self) -> DagStore: ...

"""Fixtures for the scale tests: API/worker processes on the session's Redis.

The Redis server and the per-test database (``redis_server``, ``redis_url``) are
the shared fixtures of ``tests/conftest.py``. The API and worker processes are the
service tests' :class:`~tests.live_service.Service` with ``SVDAG_QUEUE_URL``
pointing at that database; several of them on one data directory stand for hosts
sharing one file system.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

from svdag_service.jobs.redis_state import RedisJobState
from tests.live_service import Service


class RedisService(Service):
    """:class:`Service` on a Redis queue: an API process and its workers on one "host"."""

    def __init__(self, data: Path, redis_url: str, env: dict[str, str] | None = None) -> None:
        super().__init__(data, {"SVDAG_QUEUE_URL": redis_url, **(env or {})})
        self.state = RedisJobState(redis_url)

    def _worker_registered(self, pid: int) -> bool:
        return any(w.pid == pid and w.device for w in self.state.live_workers(0.0))

    def wait_workers(self, procs: list[subprocess.Popen[bytes]], timeout: float = 90) -> None:
        """Wait until every worker in ``procs`` has checked in with its OpenCL device."""
        deadline = time.monotonic() + timeout
        waiting = list(procs)
        while waiting:
            for proc in waiting:
                if proc.poll() is not None:
                    raise RuntimeError(f"a worker exited with {proc.returncode}: {self.logs()}")
            waiting = [p for p in waiting if not self._worker_registered(p.pid)]
            if time.monotonic() > deadline:
                raise RuntimeError(f"workers not ready in {timeout:.0f} s\n{self.logs()}")
            time.sleep(0.1)

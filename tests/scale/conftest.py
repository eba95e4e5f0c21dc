"""Fixtures for the scale tests: a real Redis server and API/worker processes on it.

The session's Redis is Debian's ``redis-server``, installed with apt-get when it is
missing (as root), started on a free loopback port with a temporary directory and
no persistence. Each test gets a database of its own (flushed first). The API and
worker processes are the service tests' :class:`~tests.live_service.Service`
with ``SVDAG_QUEUE_URL`` pointing at that database; several of them on one data
directory stand for hosts sharing one file system.
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from svdag_service.jobs.redis_state import RedisJobState
from tests.live_service import Service, free_port

_DATABASES = itertools.count(1)


def _install_redis() -> str | None:
    """``redis-server``'s path, installing Debian's package when missing; ``None``: impossible."""
    found = shutil.which("redis-server")
    if found:
        return found
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        return None
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    install = ["apt-get", "install", "-y", "-q", "--no-install-recommends", "redis-server"]
    subprocess.run(install, env=env, capture_output=True, timeout=600, check=False)
    if not shutil.which("redis-server"):  # stale package lists: refresh them once
        subprocess.run(["apt-get", "update", "-q"], env=env, capture_output=True, timeout=600)
        subprocess.run(install, env=env, capture_output=True, timeout=600, check=False)
    return shutil.which("redis-server")


@pytest.fixture(scope="session")
def redis_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A private ``redis-server`` on loopback; yields its base URL ``redis://127.0.0.1:PORT``."""
    exe = _install_redis()
    if exe is None:
        pytest.skip(
            "redis-server is missing and cannot be installed here "
            "(needs root and apt-get: apt-get install redis-server)"
        )
    workdir = tmp_path_factory.mktemp("redis")
    port = free_port()
    log = open(workdir / "redis.log", "wb")  # noqa: SIM115
    proc = subprocess.Popen(
        [
            exe,
            "--bind",
            "127.0.0.1",
            "--port",
            str(port),
            "--dir",
            str(workdir),
            "--save",
            "",
            "--appendonly",
            "no",
            "--databases",
            "64",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"redis://127.0.0.1:{port}"
    try:
        state = RedisJobState(f"{url}/0")
        deadline = time.monotonic() + 20
        while True:
            try:
                state.ping()
                break
            except Exception:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(
                        f"redis-server did not start: {(workdir / 'redis.log').read_text()}"
                    ) from None
                time.sleep(0.05)
        yield url
    finally:
        proc.terminate()
        proc.wait(10)
        log.close()


@pytest.fixture
def redis_url(redis_server: str) -> str:
    """A fresh, empty database of the session's Redis, as a queue URL."""
    url = f"{redis_server}/{next(_DATABASES) % 64}"
    RedisJobState(url).r.flushdb()
    return url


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

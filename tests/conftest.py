"""Fixtures shared by the test packages: a real Redis server.

The session's Redis is Debian's ``redis-server``, installed with apt-get when it is
missing (as root), started on a free loopback port with a temporary directory and
no persistence; tests that cannot have one are skipped. Each test that asks for
:func:`redis_url` gets a database of its own, flushed first (the scale tests run
API and worker processes on it, the job-state contract tests a
:class:`~svdag_service.jobs.redis_state.RedisJobState`).
"""

from __future__ import annotations

import itertools
import shutil
import subprocess
import time
from collections.abc import Iterator

import pytest

from svdag_service.jobs.redis_state import RedisJobState
from tests.live_service import free_port
from tests.system_packages import apt_install

_DATABASES = itertools.count(1)


def _install_redis() -> str | None:
    """``redis-server``'s path, installing Debian's package when missing; ``None``: impossible."""
    if not shutil.which("redis-server"):
        apt_install("redis-server")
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
        deadline = time.monotonic() + 120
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

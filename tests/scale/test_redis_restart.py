"""Redis restarted in the middle of builds loses no accepted job, with the persistence
the service needs: append-only file, fsynced at every write (``appendfsync always``).

Redis runs here as a process of this test (not the session's shared server) so that it
can be killed with SIGKILL, as a crash or an OOM kill would, and started again on the
same port and directory.
"""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from svdag_service.jobs.redis_state import RedisJobState
from tests.conftest import _install_redis
from tests.live_service import free_port
from tests.paths import MESHES

from .conftest import RedisService


class RedisProcess:
    """A redis-server with AOF on ``port`` and ``workdir``, killed and started at will."""

    def __init__(self, exe: str, workdir: Path) -> None:
        self.exe, self.workdir, self.port = exe, workdir, free_port()
        self.proc: subprocess.Popen[bytes] | None = None
        self.url = f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        log = open(self.workdir / "redis.log", "ab")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [self.exe, "--bind", "127.0.0.1", "--port", str(self.port), "--dir",
             str(self.workdir), "--save", "", "--appendonly", "yes", "--appendfsync", "always"],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        deadline = time.monotonic() + 60
        while True:
            try:
                RedisJobState(self.url).ping()
                return
            except Exception:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError((self.workdir / "redis.log").read_text()) from None
                time.sleep(0.05)

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)


@pytest.fixture
def redis(tmp_path: Path) -> Iterator[RedisProcess]:
    exe = _install_redis()
    if exe is None:
        pytest.skip("redis-server is missing and cannot be installed here")
    (tmp_path / "redis").mkdir()
    server = RedisProcess(exe, tmp_path / "redis")
    server.start()
    try:
        yield server
    finally:
        server.stop()


def _bunny(tag: str) -> bytes:
    return (MESHES / "stanford_bunny.obj").read_bytes() + f"\n# {tag}\n".encode()


def test_redis_killed_mid_build_loses_no_accepted_job(redis: RedisProcess, tmp_path: Path) -> None:
    svc = RedisService(tmp_path / "data", redis.url)
    try:
        svc.start_api()
        svc.wait_workers([svc.start_worker(wait=False)], timeout=600)
        ids = [
            svc.upload(_bunny(f"redis-restart-{i}"), "b.obj", depth=11).json()["id"]
            for i in range(3)
        ]
        deadline = time.monotonic() + 600
        while (job := svc.state.get(ids[0])) is None or job.status != "running":
            assert time.monotonic() < deadline, svc.logs()
            time.sleep(0.05)
        redis.kill()
        time.sleep(3)  # builds go on; heartbeats, claims and completions fail meanwhile
        redis.start()
        for job_id in ids:
            done = svc.wait_job(job_id, timeout=600)
            assert done["status"] == "done", (done, svc.logs())
            assert svc.http.get(f"/dag/{job_id}").status_code == 200
    finally:
        svc.close()

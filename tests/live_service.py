"""A real svdag service for the tests: ``svdag serve`` and ``svdag worker`` processes
on a free loopback port and a temporary data directory (used by the service and the
client tests alike).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from svdag._config import DEFAULT_LIMITS
from tests.paths import MESHES as MESHES  # re-exported: the service tests import it from here

BASE_ENV = {
    # Rate limits are tested on services of their own; the shared ones serve many tests.
    "SVDAG_RATE_BUILD": "0",
    "SVDAG_RATE_RAYS": "0",
    "SVDAG_RATE_RENDER": "0",
    "SVDAG_LEASE_SECONDS": "1.5",
    "SVDAG_QUEUE_POLL_SECONDS": "0.1",
    "SVDAG_STORE_TOUCH_SECONDS": "0",
    "SVDAG_LOG_LEVEL": "warning",
    "SVDAG_MAX_DEPTH": "12",
    # Test rays of every build: few, so builds stay fast; 10,000 checked against the mesh.
    "SVDAG_TEST_RAYS": "20000",
    "SVDAG_TEST_RAY_SAMPLE": "10000",
}


STARTUP_SECONDS = 600
"""Longest wait for a worker to get ready: no test may depend on the machine's speed."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Service:
    """One API process and its workers on one data directory."""

    def __init__(
        self, data: Path, env: dict[str, str] | None = None, program: list[str] | None = None
    ) -> None:
        """``program``: the ``svdag`` command to run (default: this interpreter's)."""
        self.data = data
        self.program = program or [sys.executable, "-m", "svdag.cli"]
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, **BASE_ENV, **(env or {}), "SVDAG_DATA": str(data)}
        self.api: subprocess.Popen[bytes] | None = None
        self.workers: list[subprocess.Popen[bytes]] = []
        # Idle connections dropped before the server's keep-alive ends (the client's pool).
        self.http = httpx.Client(base_url=self.url, timeout=30, limits=DEFAULT_LIMITS)
        self._logs = data.parent / f"{data.name}-logs"
        self._logs.mkdir(parents=True, exist_ok=True)

    def _spawn(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        log = open(self._logs / f"{name}-{time.monotonic_ns()}.log", "wb")  # noqa: SIM115
        return subprocess.Popen(
            [*self.program, *args],
            env=self.env,
            cwd=self.data.parent,
            stdout=log,
            stderr=subprocess.STDOUT,
        )

    def start_api(self, workers: int = 0, timeout: float = 300) -> None:
        """Start ``svdag serve --workers N``: until it is alive (``/healthz``), or, when it
        starts workers of its own, until it is ready (``/readyz``)."""
        self.api = self._spawn(
            "api", "serve", "--workers", str(workers), "--host", "127.0.0.1",
            "--port", str(self.port),
        )  # fmt: skip
        probe = "/readyz" if workers else "/healthz"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.api.poll() is not None:
                raise RuntimeError(f"the API exited with {self.api.returncode}: {self.logs()}")
            try:
                if self.http.get(probe).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"the API was not up in {timeout:.0f} s: {self.logs()}")

    def stop_api(self) -> None:
        if self.api is not None and self.api.poll() is None:
            self.api.send_signal(signal.SIGTERM)
            try:
                self.api.wait(30)
            except subprocess.TimeoutExpired:
                self.api.kill()
                self.api.wait()
        self.api = None

    def start_worker(self, wait: bool = True) -> subprocess.Popen[bytes]:
        """Start ``svdag worker``; with ``wait``, until it reports its OpenCL device.

        The wait is long: a builder child on a cold PoCL cache and a busy machine compiles
        its kernels for minutes; a healthy start returns as soon as it is ready.
        """
        proc = self._spawn("worker", "worker")
        self.workers.append(proc)
        if wait:
            deadline = time.monotonic() + STARTUP_SECONDS
            while time.monotonic() < deadline:
                if proc.poll() is not None:
                    raise RuntimeError(f"the worker exited with {proc.returncode}: {self.logs()}")
                if self._worker_registered(proc.pid):
                    return proc
                time.sleep(0.1)
            raise RuntimeError(f"the worker did not get ready in {STARTUP_SECONDS} s")
        return proc

    def _worker_registered(self, pid: int) -> bool:
        import sqlite3

        db = self.data / "jobs.sqlite3"
        if not db.exists():
            return False
        with sqlite3.connect(db, timeout=10) as conn:
            row = conn.execute(
                "SELECT device FROM workers WHERE pid = ? AND device IS NOT NULL", (pid,)
            ).fetchone()
        return row is not None

    def stop_workers(self) -> None:
        for proc in self.workers:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.workers:
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.workers = []

    def close(self) -> None:
        self.stop_workers()
        self.stop_api()
        self.http.close()

    def logs(self) -> str:
        parts = [
            f"--- {path.name}\n{path.read_text(errors='replace')[-4000:]}"
            for path in sorted(self._logs.iterdir())
        ]
        return "\n".join(parts)

    # HTTP helpers

    def upload(
        self,
        content: bytes,
        filename: str = "mesh.obj",
        **fields: Any,
    ) -> httpx.Response:
        data = {k: str(v) for k, v in fields.items()}
        return self.http.post("/build", files={"mesh": (filename, content)}, data=data)

    def wait_running(self, job_id: str, timeout: float = STARTUP_SECONDS) -> dict[str, Any]:
        """The job once a worker builds it (stage load, voxelize or reduce)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            job: dict[str, Any] = self.http.get(f"/jobs/{job_id}").json()
            if job["status"] == "running" and job["stage"] in ("load", "voxelize", "reduce"):
                return job
            assert job["status"] in ("queued", "running"), job
            time.sleep(0.05)
        raise AssertionError(f"job {job_id} did not start\n{self.logs()}")

    def wait_job(
        self, job_id: str, until: tuple[str, ...] = ("done", "failed"), timeout: float = 600
    ) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            body: dict[str, Any] = self.http.get(f"/jobs/{job_id}").json()
            if body["status"] in until:
                return body
            if time.monotonic() > deadline:
                raise AssertionError(f"job {job_id} still {body} after {timeout} s\n{self.logs()}")
            time.sleep(0.1)

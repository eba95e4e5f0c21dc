"""Fixtures for the service tests: a real uvicorn API and real worker processes.

Every service runs ``svdag serve --workers 0`` (the API alone) on a free loopback
port and a temporary data directory, plus ``svdag worker`` processes started by the
tests, so that a test can kill exactly the process it means to.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

MESHES = Path(__file__).resolve().parents[2].parent / "shared" / "meshes"
if not MESHES.is_dir():
    MESHES = Path("/work/shared/meshes")

BASE_ENV = {
    "SVDAG_LEASE_SECONDS": "1.5",
    "SVDAG_QUEUE_POLL_SECONDS": "0.1",
    "SVDAG_STORE_TOUCH_SECONDS": "0",
    "SVDAG_LOG_LEVEL": "warning",
    "SVDAG_MAX_DEPTH": "12",
    # Test rays of every build: few, so builds stay fast; 10,000 checked against the mesh.
    "SVDAG_TEST_RAYS": "20000",
    "SVDAG_TEST_RAY_SAMPLE": "10000",
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def children_of(pid: int) -> list[int]:
    """Direct child pids of ``pid`` (from /proc)."""
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out.extend(int(t) for t in text)
    return out


def builder_of(worker_pid: int) -> int:
    """The pid of a worker's builder child (the spawned process, not a resource tracker)."""
    for pid in children_of(worker_pid):
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        if b"spawn_main" in cmdline:
            return pid
    raise AssertionError(f"worker {worker_pid} has no builder child")


class Service:
    """One API process and its workers on one data directory."""

    def __init__(self, data: Path, env: dict[str, str] | None = None) -> None:
        self.data = data
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, **BASE_ENV, **(env or {}), "SVDAG_DATA": str(data)}
        self.api: subprocess.Popen[bytes] | None = None
        self.workers: list[subprocess.Popen[bytes]] = []
        self.http = httpx.Client(base_url=self.url, timeout=30)
        self._logs = data.parent / f"{data.name}-logs"
        self._logs.mkdir(parents=True, exist_ok=True)

    def _spawn(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        log = open(self._logs / f"{name}-{time.monotonic_ns()}.log", "wb")  # noqa: SIM115
        return subprocess.Popen(
            [sys.executable, "-m", "svdag.cli", *args],
            env=self.env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )

    def start_api(self) -> None:
        self.api = self._spawn(
            "api", "serve", "--workers", "0", "--host", "127.0.0.1", "--port", str(self.port)
        )
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if self.api.poll() is not None:
                raise RuntimeError(f"the API exited with {self.api.returncode}: {self.logs()}")
            try:
                if self.http.get("/healthz").status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError("the API did not start in 30 s")

    def stop_api(self) -> None:
        if self.api is not None and self.api.poll() is None:
            self.api.send_signal(signal.SIGTERM)
            self.api.wait(20)
        self.api = None

    def start_worker(self, wait: bool = True) -> subprocess.Popen[bytes]:
        """Start ``svdag worker``; with ``wait``, until it reports its OpenCL device."""
        proc = self._spawn("worker", "worker")
        self.workers.append(proc)
        if wait:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                if proc.poll() is not None:
                    raise RuntimeError(f"the worker exited with {proc.returncode}: {self.logs()}")
                if self._worker_registered(proc.pid):
                    return proc
                time.sleep(0.1)
            raise RuntimeError("the worker did not get ready in 60 s")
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
        parts = []
        for path in sorted(self._logs.iterdir()):
            parts.append(f"--- {path.name}\n{path.read_text(errors='replace')[-4000:]}")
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

    def wait_job(
        self, job_id: str, until: tuple[str, ...] = ("done", "failed"), timeout: float = 90
    ) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            body: dict[str, Any] = self.http.get(f"/jobs/{job_id}").json()
            if body["status"] in until:
                return body
            if time.monotonic() > deadline:
                raise AssertionError(f"job {job_id} still {body} after {timeout} s\n{self.logs()}")
            time.sleep(0.1)


def mesh_bytes(name: str) -> bytes:
    return (MESHES / name).read_bytes()


def variant(name: str, tag: str) -> bytes:
    """The mesh ``name`` with a comment line added: the same triangles, another build id."""
    return mesh_bytes(name) + f"\n# variant {tag}\n".encode()


@pytest.fixture(scope="session")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """The shared service: API plus two workers; small uploads are parsed at upload;
    at most 5000 rays per npy request (100 per JSON one), 2,000,000 per render."""
    svc = Service(
        tmp_path_factory.mktemp("svc") / "data",
        {
            "SVDAG_CHECK_UPLOAD_MAX_BYTES": "65536",
            "SVDAG_MAX_RAYS_PER_REQUEST": "5000",
            "SVDAG_MAX_JSON_RAYS": "100",
            "SVDAG_RENDER_MAX_AO": "16",
            "SVDAG_RENDER_MAX_RAYS": "2000000",
        },
    )
    try:
        svc.start_api()
        svc.start_worker()
        svc.start_worker()
        yield svc
    finally:
        svc.close()


@pytest.fixture
def fresh_service(tmp_path: Path) -> Iterator[Service]:
    """A service of its own (no worker started yet), for tests that kill or restart it."""
    svc = Service(tmp_path / "data")
    try:
        svc.start_api()
        yield svc
    finally:
        svc.close()

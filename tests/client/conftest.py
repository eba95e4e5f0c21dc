"""Fixtures of the client tests: the real service (uvicorn + a worker) and the app in process.

``live`` runs ``svdag serve --workers 1`` on a free loopback port and a temporary
data directory; ``asgi_app`` is ``create_app`` on the same data directory, so that an
:class:`svdag.AsyncClient` on ``httpx.ASGITransport`` talks to the app in this process
while the live service's worker builds its jobs. Both skip only while
``svdag_service.api`` cannot be imported.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

MESHES = Path(__file__).resolve().parents[2].parent / "shared" / "meshes"
if not MESHES.is_dir():
    MESHES = Path("/work/shared/meshes")

SERVICE_ENV = {
    "SVDAG_QUEUE_POLL_SECONDS": "0.1",
    "SVDAG_LOG_LEVEL": "warning",
    "SVDAG_MAX_DEPTH": "12",
    "SVDAG_TEST_RAYS": "20000",
    "SVDAG_TEST_RAY_SAMPLE": "10000",
    # No parse at upload: a bad mesh is accepted and fails in the worker (BuildFailed).
    "SVDAG_CHECK_UPLOAD_MAX_BYTES": "0",
}


@dataclass
class Live:
    url: str
    data: Path
    log: Path

    def logs(self) -> str:
        return self.log.read_text(errors="replace")[-6000:]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@pytest.fixture(scope="session")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    pytest.importorskip("svdag_service.api", reason="the service is not importable")
    root = tmp_path_factory.mktemp("client-live")
    port = _free_port()
    service = Live(url=f"http://127.0.0.1:{port}", data=root / "data", log=root / "serve.log")
    env = {**os.environ, **SERVICE_ENV, "SVDAG_DATA": str(service.data)}
    args = ["serve", "--workers", "1", "--host", "127.0.0.1", "--port", str(port)]
    with open(service.log, "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "svdag.cli", *args],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + 90
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"svdag serve exited with {proc.returncode}:\n{service.logs()}")
            try:
                if httpx.get(f"{service.url}/readyz", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"svdag serve not ready in 90 s:\n{service.logs()}")
            time.sleep(0.1)
        yield service
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture
def asgi_app(live: Live) -> Any:
    """The API app in this process, on the live service's data directory (and worker)."""
    from svdag_service.api import create_app
    from svdag_service.settings import Settings

    return create_app(Settings(data=live.data, queue_poll_seconds=0.1, max_depth=12))


def mesh_path(name: str) -> Path:
    return MESHES / name


def unique_obj(tag: str) -> bytes:
    """suzanne.obj with a comment added: the same triangles under a build id of its own."""
    return (MESHES / "suzanne.obj").read_bytes() + f"\n# {tag} {time.time_ns()}\n".encode()

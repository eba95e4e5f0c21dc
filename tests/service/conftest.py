"""Fixtures for the service tests: a real uvicorn API and real worker processes.

Every service runs ``svdag serve --workers 0`` (the API alone) on a free loopback
port and a temporary data directory, plus ``svdag worker`` processes started by the
tests, so that a test can kill exactly the process it means to.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.live_service import MESHES, Service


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

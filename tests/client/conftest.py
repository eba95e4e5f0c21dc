"""Fixtures of the client tests: the real service (uvicorn + a worker) and the app in process.

``live`` runs ``svdag serve --workers 1`` on a free loopback port and a temporary
data directory (:class:`tests.live_service.Service`); ``asgi_app`` is ``create_app``
on the same data directory, so that an :class:`svdag.AsyncClient` on
``httpx.ASGITransport`` talks to the app in this process while the live service's
worker builds its jobs. Both skip only while ``svdag_service.api`` cannot be imported.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.live_service import Service
from tests.paths import MESHES

# No parse at upload: a bad mesh is accepted and fails in the worker (BuildFailed).
CLIENT_ENV = {"SVDAG_CHECK_UPLOAD_MAX_BYTES": "0"}


@pytest.fixture(scope="session")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    pytest.importorskip("svdag_service.api", reason="the service is not importable")
    service = Service(tmp_path_factory.mktemp("client-live") / "data", CLIENT_ENV)
    try:
        service.start_api(workers=1, timeout=90)
        yield service
    finally:
        service.close()


@pytest.fixture
def asgi_app(live: Service) -> Any:
    """The API app in this process, on the live service's data directory (and worker)."""
    from svdag_service.api import create_app
    from svdag_service.settings import Settings

    return create_app(
        Settings(
            data=live.data,
            queue_poll_seconds=0.1,
            max_depth=12,
            rate_build=0,
            rate_rays=0,
            rate_render=0,
        )
    )


def mesh_path(name: str) -> Path:
    return MESHES / name


def unique_obj(tag: str) -> bytes:
    """suzanne.obj with a comment added: the same triangles under a build id of its own."""
    return (MESHES / "suzanne.obj").read_bytes() + f"\n# {tag} {time.time_ns()}\n".encode()

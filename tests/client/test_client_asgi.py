"""svdag.AsyncClient in process, on httpx.ASGITransport to the real app.

``asgi_app`` shares the live service's data directory, so its worker builds the jobs
submitted here; ``idle_app`` has a data directory of its own and no worker, so its
jobs stay queued (409 on download, time-outs while waiting).
"""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import Coroutine
from pathlib import Path
from typing import Any, TypeVar

import httpx
import pytest

from svdag import (
    DAG,
    APIError,
    AsyncClient,
    AsyncJob,
    BuildFailed,
    BuildTimeout,
    Client,
    NotFound,
    SvdagError,
    TransportError,
)
from tests.client.conftest import mesh_path, unique_obj

SUZANNE = mesh_path("suzanne.obj")
BASE = "http://svdag.test"
T = TypeVar("T")


def run(coro: Coroutine[Any, Any, T]) -> T:
    return asyncio.run(coro)


class Recording(httpx.AsyncBaseTransport):
    """Passes requests on, remembering (monotonic time, method, path, status)."""

    def __init__(self, inner: httpx.AsyncBaseTransport) -> None:
        self.inner = inner
        self.seen: list[tuple[float, str, str, int]] = []

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        response = await self.inner.handle_async_request(request)
        self.seen.append((time.monotonic(), request.method, request.url.path, response.status_code))
        return response


@pytest.fixture
def asgi(asgi_app: Any) -> httpx.ASGITransport:
    return httpx.ASGITransport(app=asgi_app)


@pytest.fixture
def idle_app(tmp_path: Path) -> Any:
    pytest.importorskip("svdag_service.api", reason="the service is not importable")
    from svdag_service.api import create_app
    from svdag_service.settings import Settings

    return create_app(Settings(data=tmp_path / "idle"))


def test_build_job_dag_stats_list(asgi: httpx.ASGITransport, tmp_path: Path) -> None:
    async def main() -> None:
        async with AsyncClient(BASE, transport=asgi, cache_dir=tmp_path / "c") as client:
            dag = await client.build(SUZANNE, depth=5, timeout=120)
            assert isinstance(dag, DAG)
            assert dag.voxels > 0
            job = await client.build(unique_obj("async"), depth=5, wait=False)
            assert isinstance(job, AsyncJob)
            assert job.status in ("queued", "running", "done")
            built = await job.wait(timeout=120)
            assert job.status == "done"
            assert built.voxels == dag.voxels  # same triangles
            assert (await job.refresh()) is job
            assert (await job.result()).to_bytes() == built.to_bytes()
            assert (await client.job(job.id)).status == "done"
            assert (await client.dag(job.id)).to_bytes() == built.to_bytes()
            stats = await client.stats(job.id)
            assert stats["id"] == job.id
            assert stats["stats"]["voxels"] == built.voxels
            listed = await client.list(limit=100)
            assert job.id in [item["id"] for item in listed]

    run(main())


def test_concurrent_builds(asgi: httpx.ASGITransport, tmp_path: Path) -> None:
    async def main() -> list[DAG]:
        async with AsyncClient(BASE, transport=asgi, cache_dir=tmp_path / "c") as client:
            meshes = [unique_obj(f"concurrent-{i}") for i in range(3)]
            return list(
                await asyncio.gather(*(client.build(m, depth=4, timeout=120) for m in meshes))
            )

    dags = run(main())
    assert len({d.voxels for d in dags}) == 1
    assert dags[0].voxels > 0


def test_cache_revalidates(asgi: httpx.ASGITransport, tmp_path: Path) -> None:
    recording = Recording(asgi)

    async def main() -> tuple[DAG, DAG]:
        async with AsyncClient(BASE, transport=recording, cache_dir=tmp_path / "c") as client:
            job = await client.build(SUZANNE, depth=4, wait=False)
            await job.wait(timeout=120)
            return await client.dag(job.id), await client.dag(job.id)

    first, second = run(main())
    downloads = [status for _, method, path, status in recording.seen if path.startswith("/dag/")]
    assert downloads == [200, 304, 304]  # wait() downloads, then dag() twice
    assert first.to_bytes() == second.to_bytes()


def test_errors(asgi: httpx.ASGITransport, tmp_path: Path) -> None:
    async def main() -> None:
        async with AsyncClient(BASE, transport=asgi, cache_dir=False) as client:
            with pytest.raises(NotFound) as missing:
                await client.dag("f" * 64)
            assert missing.value.status == 404
            assert missing.value.body["title"] == "Not Found"
            with pytest.raises(NotFound):
                await client.job("no-such-job")
            with pytest.raises(APIError) as unsniffable:
                await client.build(b"\x00\x01 not a mesh", depth=5)
            assert unsniffable.value.status == 422
            assert "mesh type" in str(unsniffable.value)
            bad = tmp_path / "broken.obj"
            bad.write_bytes(b"nothing here " + unique_obj("async-bad")[-30:])
            with pytest.raises(APIError) as broken:
                await client.build(bad, depth=5, timeout=120)
            if isinstance(broken.value, BuildFailed):  # parsed by the worker
                assert broken.value.detail
            else:  # or already at upload (small files are parsed there)
                assert broken.value.status == 422
                assert "triangles" in (broken.value.detail or "")

    run(main())


def test_not_built_yet_and_timeouts(idle_app: Any) -> None:
    recording = Recording(httpx.ASGITransport(app=idle_app))

    async def main() -> None:
        async with AsyncClient(BASE, transport=recording, cache_dir=False) as client:
            job = await client.build(SUZANNE, depth=5, wait=False)
            assert job.status == "queued"
            with pytest.raises(APIError) as conflict:
                await job.result()
            assert conflict.value.status == 409
            assert conflict.value.body["job_status"] == "queued"
            assert not isinstance(conflict.value, BuildFailed | NotFound)
            with pytest.raises(BuildTimeout, match="still queued") as late:
                await job.wait(timeout=1.0)
            # A build not done in time is not a transport failure (Timeout is one).
            assert not isinstance(late.value, TransportError)
            assert isinstance(late.value, SvdagError)
            assert job.id in str(late.value)
            assert job.status == "queued"
            assert job.stage == "queued"
            with pytest.raises(BuildTimeout):
                await client.build(SUZANNE, depth=5, timeout=0.0)

    run(main())
    polls = [t for t, method, path, _ in recording.seen if path.startswith("/jobs/")]
    assert len(polls) >= 4
    gaps = [b - a for a, b in itertools.pairwise(polls)]
    # Backing off: each pause longer than the one before (the last one is cut by the timeout).
    assert all(later > earlier for earlier, later in itertools.pairwise(gaps[:-1])), gaps


def test_pooled_connections_expire_before_the_servers_keep_alive() -> None:
    """The clients drop an idle connection before the service does: a request never goes
    out on a connection the server is closing (a "disconnected without a response")."""
    from svdag._config import DEFAULT_LIMITS
    from svdag_service.api.server import KEEP_ALIVE_SECONDS

    assert DEFAULT_LIMITS.keepalive_expiry is not None
    assert DEFAULT_LIMITS.keepalive_expiry <= KEEP_ALIVE_SECONDS / 2
    for client in (Client("http://127.0.0.1:1"), AsyncClient("http://127.0.0.1:1")):
        transport: Any = client._http._transport
        assert transport._pool._keepalive_expiry == DEFAULT_LIMITS.keepalive_expiry

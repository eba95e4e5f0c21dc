"""Client.raycast / Client.render and their async twins, against the real service.

Sync calls go to the live service (uvicorn + worker); async ones to the app in this
process on ``httpx.ASGITransport`` (same data directory, so the same DAGs).
"""

from __future__ import annotations

import asyncio
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from svdag import DAG, APIError, AsyncClient, BuildFailed, Client, NotFound
from tests.client.conftest import mesh_path, unique_obj
from tests.live_service import Service as Live

SUZANNE = mesh_path("suzanne.obj")
BASE = "http://svdag.test"


@pytest.fixture
def client(live: Live, tmp_path: Path) -> Iterator[Client]:
    with Client(live.url, cache_dir=tmp_path / "cache") as c:
        yield c


@pytest.fixture
def built(client: Client) -> tuple[str, DAG]:
    job = client.build(SUZANNE, depth=6, wait=False)
    return job.id, job.wait(timeout=120)


def aimed_rays(dag: DAG, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` rays from a sphere around the grid towards random points in it (float32)."""
    rng = np.random.default_rng(seed)
    g = dag.grid
    side = g.voxel_size * dag.resolution
    centre = np.asarray(g.origin) + side / 2
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    origins = centre + 1.5 * side * u
    targets = np.asarray(g.origin) + side * rng.random((n, 3))
    return origins.astype(np.float32), (targets - origins).astype(np.float32)


def test_raycast_agrees_with_the_local_dag(client: Client, built: tuple[str, DAG]) -> None:
    dag_id, dag = built
    o, d = aimed_rays(dag, 4000, seed=1)
    t, voxel = client.raycast(dag_id, o, d)
    assert t.dtype == np.float32
    assert t.shape == (4000,)
    assert voxel.dtype == np.int32
    assert voxel.shape == (4000, 3)
    hit = np.isfinite(t)
    assert 0.05 < hit.mean() < 0.95
    assert np.all(voxel[~hit] == -1)
    # The numpy DDA of the client's own DAG reader, on the same float32 rays.
    t_ref, v_ref = dag.raycast(o.astype(np.float64), d.astype(np.float64))
    same = (np.isfinite(t_ref) == hit) & np.all(v_ref == voxel, axis=1)
    assert same.mean() > 0.99
    both = hit & np.isfinite(t_ref)
    np.testing.assert_allclose(t[both & same], t_ref[both & same], rtol=1e-4, atol=1e-5)


def test_raycast_broadcasts_one_origin_and_misses(client: Client, built: tuple[str, DAG]) -> None:
    dag_id, dag = built
    o, d = aimed_rays(dag, 50, seed=2)
    t, voxel = client.raycast(dag_id, o[0], d)  # one origin, many directions
    t_each, v_each = client.raycast(dag_id, np.repeat(o[:1], 50, axis=0), d)
    np.testing.assert_array_equal(t, t_each)
    np.testing.assert_array_equal(voxel, v_each)
    t, voxel = client.raycast(dag_id, o[:2], -d[:2] * 0)  # no direction: misses
    assert np.all(np.isinf(t))
    assert np.all(voxel == -1)
    t, voxel = client.raycast(dag_id, np.zeros((0, 3)), np.zeros((0, 3)))
    assert t.shape == (0,)
    assert voxel.shape == (0, 3)
    with pytest.raises(ValueError, match=r"must be \(n, 3\) arrays"):
        client.raycast(dag_id, o[:, :2], d)


def test_raycast_errors(client: Client, built: tuple[str, DAG], tmp_path: Path) -> None:
    dag_id, dag = built
    o, d = aimed_rays(dag, 3, seed=3)
    with pytest.raises(NotFound):
        client.raycast("f" * 64, o, d)
    o[1, 2] = np.nan
    with pytest.raises(APIError) as bad:
        client.raycast(dag_id, o, d)
    assert bad.value.status == 422
    assert not isinstance(bad.value, BuildFailed)
    assert "finite" in str(bad.value)
    broken = tmp_path / "broken.obj"
    broken.write_bytes(b"no faces here\n" + unique_obj("rays-bad")[-30:])
    job = client.build(broken, depth=5, wait=False)
    with pytest.raises(BuildFailed):
        job.wait(timeout=120)
    with pytest.raises(BuildFailed):
        client.raycast(job.id, o, d)
    with pytest.raises(BuildFailed):
        client.render(job.id)


def png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def test_render(client: Client, built: tuple[str, DAG]) -> None:
    dag_id, _ = built
    default = client.render(dag_id)
    assert png_size(default) == (640, 480)
    small = client.render(dag_id, width=80, height=60, azimuth=10, elevation=-20, fov=50)
    assert png_size(small) == (80, 60)
    flat = client.render(dag_id, width=80, height=60, azimuth=10, elevation=-20, fov=50, ao=2)
    assert png_size(flat) == (80, 60)
    assert flat != small
    again = client.render(dag_id, width=80, height=60, azimuth=10.0, elevation=-20.0, fov=50.0)
    assert again == small
    with pytest.raises(APIError) as too_big:
        client.render(dag_id, width=4097)
    assert too_big.value.status == 422
    with pytest.raises(APIError):
        client.render(dag_id, elevation=120)


def test_render_samples_and_framing(client: Client, built: tuple[str, DAG]) -> None:
    dag_id, _ = built

    def shot(**options: Any) -> bytes:
        return client.render(dag_id, width=80, height=60, azimuth=30.0, **options)

    default = shot()
    assert shot(samples=4, framing="box") == default
    one, grid = shot(samples=1), shot(framing="grid")
    assert png_size(one) == png_size(grid) == (80, 60)
    assert len({default, one, grid}) == 3
    with pytest.raises(APIError) as bad:
        client.render(dag_id, samples=0)
    assert bad.value.status == 422


def test_async_twins(asgi_app: Any, client: Client, built: tuple[str, DAG]) -> None:
    dag_id, dag = built
    o, d = aimed_rays(dag, 500, seed=4)

    async def main() -> tuple[Any, bytes, bytes]:
        transport = httpx.ASGITransport(app=asgi_app)
        async with AsyncClient(BASE, transport=transport, cache_dir=False) as aio:
            hits, png = await asyncio.gather(
                aio.raycast(dag_id, o, d), aio.render(dag_id, width=48, height=32)
            )
            with pytest.raises(NotFound):
                await aio.raycast("f" * 64, o, d)
            return hits, png, await aio.render(dag_id, width=48, height=32)

    (t, voxel), png, png_again = asyncio.run(main())
    t_sync, v_sync = client.raycast(dag_id, o, d)
    np.testing.assert_array_equal(t, t_sync)
    np.testing.assert_array_equal(voxel, v_sync)
    assert png_size(png) == (48, 32)
    assert png_again == png
    assert client.render(dag_id, width=48, height=32) == png  # the same stored picture


def test_async_not_built_yet_is_409(idle_app: Any) -> None:
    async def main() -> None:
        transport = httpx.ASGITransport(app=idle_app)
        async with AsyncClient(BASE, transport=transport, cache_dir=False) as aio:
            job = await aio.build(SUZANNE, depth=5, wait=False)
            assert job.status == "queued"
            for call in (aio.raycast(job.id, [[0, 0, 0]], [[0, 0, 1]]), aio.render(job.id)):
                with pytest.raises(APIError) as queued:
                    await call
                assert queued.value.status == 409

    asyncio.run(main())


@pytest.fixture
def idle_app(tmp_path: Path) -> Any:
    from svdag_service.api import create_app
    from svdag_service.settings import Settings

    return create_app(Settings(data=tmp_path / "idle"))

"""svdag.open_remote on the live service: the queries of the downloaded DAG, through HTTP
ranges, and the bytes they cost."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

import svdag
from svdag import DAG, Client, NotFound
from svdag.remote import PAGE_BYTES, RemoteDAG
from tests.live_service import STARTUP_SECONDS, Service
from tests.paths import MESHES


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """A service of this module's own, with the generous start-up bound."""
    pytest.importorskip("svdag_service.api", reason="the service is not importable")
    service = Service(tmp_path_factory.mktemp("remote") / "data")
    try:
        service.start_api(workers=1, timeout=STARTUP_SECONDS)
        yield service
    finally:
        service.close()


@pytest.fixture(scope="module")
def client(live: Service) -> Iterator[Client]:
    with Client(live.url, cache_dir=False) as c:
        yield c


@pytest.fixture(scope="module")
def built(client: Client) -> tuple[str, DAG]:
    job = client.build(MESHES / "stanford_bunny.obj", depth=11, wait=False)
    job.wait(timeout=600)
    return job.id, client.dag(job.id)


@pytest.fixture(scope="module")
def colored(client: Client) -> tuple[str, DAG]:
    job = client.build(MESHES / "suzanne.obj", depth=7, colors=True, wait=False)
    job.wait(timeout=600)
    return job.id, client.dag(job.id)


def test_answers_are_the_downloaded_dags(client: Client, built: tuple[str, DAG]) -> None:
    dag_id, local = built
    remote = svdag.open_remote(dag_id, client=client)
    assert isinstance(remote, RemoteDAG)
    assert remote.header == local.header
    assert remote.grid == local.grid
    assert (remote.depth, remote.voxels, remote.levels) == (local.depth, local.voxels, local.levels)
    rng = np.random.default_rng(0)
    n = local.resolution
    points = local.grid.to_mesh(rng.random((5000, 3)) * n)
    surface = np.concatenate(list(local.iter_voxels(chunk_size=1 << 12)))[:2000]
    points = np.concatenate([points, local.grid.voxel_center(surface)])
    assert np.array_equal(remote.contains(points), local.contains(points))
    origins = local.grid.to_mesh(rng.random((300, 3)) * n)
    directions = rng.normal(size=(300, 3))
    t, v = remote.raycast(origins, directions)
    t2, v2 = local.raycast(origins, directions)
    assert np.array_equal(t, t2)
    assert np.array_equal(v, v2)
    box = [[n // 3, n // 3, n // 3], [n // 3 + 40, n // 3 + 50, n // 3 + 60]]
    assert np.array_equal(remote.to_dense(box), local.to_dense(box))
    assert remote.voxel_count(box) == local.voxel_count(box)
    assert remote.voxel_count() == local.voxels


def test_contains_costs_pages_not_the_file(client: Client, built: tuple[str, DAG]) -> None:
    dag_id, local = built
    size = len(local.to_bytes())
    remote = svdag.open_remote(dag_id, client=client, max_pages=4096)
    head = remote.bytes_transferred
    assert head <= PAGE_BYTES
    rng = np.random.default_rng(1)
    surface = np.concatenate(list(local.iter_voxels(chunk_size=1 << 14)))
    picks = surface[rng.choice(len(surface), 100)]
    assert remote.contains(local.grid.voxel_center(picks)).all()
    spent = remote.bytes_transferred - head
    # 100 point queries, about a page per level each at most: far below the file.
    assert spent <= 100 * local.depth * PAGE_BYTES
    assert spent < size
    again = remote.bytes_transferred
    remote.contains(local.grid.voxel_center(picks[:10]))
    assert remote.bytes_transferred == again  # the pages are cached


def test_by_url_and_errors(live: Service, client: Client, built: tuple[str, DAG]) -> None:
    dag_id, local = built
    with svdag.open_remote(f"{live.url}/dag/{dag_id}") as remote:
        assert remote.voxels == local.voxels
    with pytest.raises(NotFound):
        svdag.open_remote("0" * 64, client=client)
    with pytest.raises(ValueError, match="not the URL of a DAG"):
        svdag.open_remote(f"{live.url}/jobs/x")


def test_colours(client: Client, colored: tuple[str, DAG]) -> None:
    dag_id, local = colored
    remote = svdag.open_remote(dag_id, client=client)
    assert remote.has_colors
    voxels = np.concatenate(list(local.iter_voxels()))[::7]
    assert np.array_equal(remote.colors(voxels), local.colors(voxels))
    rng = np.random.default_rng(2)
    origins = local.grid.to_mesh(rng.random((100, 3)) * local.resolution)
    directions = rng.normal(size=(100, 3))
    _t, v, c = remote.raycast(origins, directions, colors=True)
    _t2, v2, c2 = local.raycast(origins, directions, colors=True)
    assert np.array_equal(v, v2)
    assert np.array_equal(c, c2)

"""svdag.Client and the svdag submit/get commands against the real service (uvicorn + worker)."""

from __future__ import annotations

import asyncio
import io
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from numpy.typing import NDArray

import svdag._flows
from svdag import (
    DAG,
    APIError,
    AsyncClient,
    BuildCancelled,
    BuildFailed,
    BuildTimeout,
    Client,
    FormatError,
    Job,
    NotFound,
    Timeout,
    TransportError,
)
from svdag.cli import main as svdag_main
from tests.client.conftest import mesh_path, unique_obj
from tests.live_service import Service as Live

SUZANNE = mesh_path("suzanne.obj")
UNKNOWN = "0" * 64


class Recording(httpx.BaseTransport):
    """Real HTTP, remembering each request and the status it got."""

    def __init__(self) -> None:
        self.inner = httpx.HTTPTransport()
        self.seen: list[tuple[httpx.Request, int]] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = self.inner.handle_request(request)
        self.seen.append((request, response.status_code))
        return response

    def close(self) -> None:
        self.inner.close()


def obj_vertices(path: Path) -> NDArray[np.float64]:
    rows = [line.split()[1:4] for line in path.read_text().splitlines() if line.startswith("v ")]
    return np.array(rows, dtype=np.float64)


@pytest.fixture
def client(live: Live, tmp_path: Path) -> Iterator[Client]:
    with Client(live.url, cache_dir=tmp_path / "cache") as c:
        yield c


def test_build_waits_and_returns_the_dag(client: Client) -> None:
    dag = client.build(SUZANNE, depth=6, timeout=120)
    assert isinstance(dag, DAG)
    assert dag.depth == 6
    assert dag.voxels > 0
    job = client.build(SUZANNE, depth=6, wait=False)
    assert job.status == "done"  # built already: 200 from POST /build
    info = client.stats(job.id)
    assert info["size"] == len(dag.to_bytes())
    served = info["stats"]
    for key in ("voxels", "dag_nodes", "svo_nodes", "dag_bytes", "svo_bytes", "levels", "grid"):
        assert dag.stats[key] == served[key], key
    # A conservative voxelization: every vertex lies in a set voxel...
    vertices = obj_vertices(SUZANNE)
    assert dag.contains(vertices).mean() > 0.99
    # ...so a ray from outside to a vertex hits at or before it.
    inside = dag.contains(vertices)
    far = vertices.mean(axis=0) + 10 * (vertices.max(axis=0) - vertices.min(axis=0))
    t, voxel = dag.raycast(np.broadcast_to(far, vertices.shape), vertices - far)
    assert np.all(t[inside] <= 1 + 1e-9)
    assert np.all(voxel[inside] >= 0)


def test_job_without_waiting(client: Client) -> None:
    job = client.build(unique_obj("job"), depth=5, wait=False)
    assert isinstance(job, Job)
    assert len(job.id) == 64
    assert job.status in ("queued", "running", "done")
    assert 0 <= job.progress <= 1
    dag = job.wait(timeout=120)
    assert job.status == "done"
    assert job.done
    assert job.progress == 1
    assert job.finished_at is not None
    assert job.created_at is not None
    assert job.refresh() is job
    assert job.status == "done"
    assert job.result().to_bytes() == dag.to_bytes()
    again = client.job(job.id)
    assert again.id == job.id
    assert again.status == "done"
    assert again.data["links"]["dag"]


def test_the_same_upload_is_the_same_build(client: Client) -> None:
    data = SUZANNE.read_bytes()
    first = client.build(SUZANNE, depth=5)
    by_path = client.build(SUZANNE, depth=5, wait=False)
    by_bytes = client.build(data, depth=5, wait=False)  # no name: the server sniffs OBJ
    with SUZANNE.open("rb") as f:
        by_file = client.build(f, depth=5, wait=False)
    by_buffer = client.build(io.BytesIO(data), depth=5, wait=False)
    assert by_path.status == "done"  # 200: already built
    assert by_path.id == by_bytes.id == by_file.id == by_buffer.id
    assert by_bytes.result().to_bytes() == first.to_bytes()


def test_trimesh_input(client: Client) -> None:
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.load(SUZANNE, force="mesh")
    dag = client.build(mesh, depth=5, timeout=120)
    assert dag.voxels == client.build(SUZANNE, depth=5).voxels  # the same triangles


def test_bounds(client: Client) -> None:
    dag = client.build(SUZANNE, depth=5, bounds=(-4.0, 0.0, 2.0, 4.0), timeout=120)
    assert dag.grid.origin == (-4.0, 0.0, 2.0)
    assert dag.grid.voxel_size == 4.0 / 32
    with pytest.raises(ValueError, match="bounds"):
        client.build(SUZANNE, depth=5, bounds=(1.0, 2.0, 3.0))


def test_dag_download_is_cached_by_etag(live: Live, tmp_path: Path) -> None:
    with Client(live.url, cache_dir=tmp_path / "cache") as c:
        job = c.build(SUZANNE, depth=5, wait=False)
        job.wait(timeout=120)
    recording = Recording()
    with Client(live.url, cache_dir=tmp_path / "cache2", transport=recording) as c:
        first = c.dag(job.id)
        second = c.dag(job.id)
    (req1, status1), (req2, status2) = recording.seen
    assert status1 == 200
    assert "if-none-match" not in req1.headers
    assert status2 == 304
    assert req2.headers["if-none-match"].startswith('"')
    assert first.to_bytes() == second.to_bytes()
    # A damaged cache entry is fetched again in full.
    (entry,) = (tmp_path / "cache2").iterdir()
    entry.write_bytes(entry.read_bytes()[:-8])
    recording.seen.clear()
    with Client(live.url, cache_dir=tmp_path / "cache2", transport=recording) as c:
        third = c.dag(job.id)
    assert [status for _, status in recording.seen] == [304, 200]
    assert third.to_bytes() == first.to_bytes()


def test_download_streams_the_file(live: Live, tmp_path: Path) -> None:
    with Client(live.url, cache_dir=False) as c:
        job = c.build(SUZANNE, depth=6, wait=False)
        saved = job.download(tmp_path / "job.svdag", timeout=120)
        again = c.download(job.id, tmp_path / "again.svdag", progress=True)
        assert saved.read_bytes() == again.read_bytes() == c.dag(job.id).to_bytes()
        with pytest.raises(NotFound):
            c.download(UNKNOWN, tmp_path / "missing.svdag")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.svdag", "job.svdag"]


def test_async_download(live: Live, tmp_path: Path) -> None:
    async def run() -> tuple[Path, bytes]:
        async with AsyncClient(live.url, cache_dir=False) as c:
            job = await c.build(SUZANNE, depth=5, wait=False)
            saved = await job.download(tmp_path / "a.svdag", timeout=120)
            return saved, (await c.dag(job.id)).to_bytes()

    saved, data = asyncio.run(run())
    assert saved.read_bytes() == data


def test_no_cache(live: Live, tmp_path: Path) -> None:
    recording = Recording()
    with Client(live.url, cache_dir=False, transport=recording) as c:
        job_id = c.build(SUZANNE, depth=5, wait=False).id
        c.dag(job_id)
        c.dag(job_id)
    assert [s for r, s in recording.seen if r.method == "GET"] == [200, 200]


def test_errors(client: Client) -> None:
    with pytest.raises(NotFound) as not_found:
        client.job(UNKNOWN)
    err = not_found.value
    assert err.status == 404
    assert err.title
    assert err.detail
    assert UNKNOWN in err.detail
    assert err.type == "about:blank"
    assert err.body["status"] == 404
    with pytest.raises(NotFound):
        client.dag(UNKNOWN)
    with pytest.raises(NotFound):
        client.stats(UNKNOWN)
    with pytest.raises(APIError) as bad_depth:
        client.build(SUZANNE, depth=99)
    assert bad_depth.value.status == 422
    assert "depth" in (bad_depth.value.detail or "")
    assert not isinstance(bad_depth.value, BuildFailed)


def test_build_failed(client: Client, tmp_path: Path) -> None:
    bad = tmp_path / "broken.obj"
    bad.write_bytes(b"this is not a mesh at all\n" + unique_obj("bad")[-30:])
    with pytest.raises(BuildFailed) as failed:
        client.build(bad, depth=5, timeout=120)
    assert failed.value.detail
    assert failed.value.body["status"] == "failed"
    job = client.build(bad, depth=5, wait=False)
    with pytest.raises(BuildFailed) as again:
        job.wait(timeout=120)
    assert again.value.detail == failed.value.detail == job.error
    with pytest.raises(BuildFailed):
        job.result()
    with pytest.raises(BuildFailed) as from_dag:
        client.dag(job.id)
    assert from_dag.value.status == 422
    assert from_dag.value.detail == job.error


def test_wait_timeout(client: Client) -> None:
    with pytest.raises(BuildTimeout, match="still queued") as late:
        client.build(unique_obj("timeout"), depth=6, timeout=0.0)
    assert not isinstance(late.value, TransportError)  # the server answered every poll


def test_transport_errors() -> None:
    with socket.socket() as closed:
        closed.bind(("127.0.0.1", 0))
        port = closed.getsockname()[1]
    with Client(f"http://127.0.0.1:{port}", cache_dir=False) as c:
        with pytest.raises(TransportError) as refused:
            c.job(UNKNOWN)
        assert not isinstance(refused.value, Timeout)
        assert isinstance(refused.value.__cause__, httpx.ConnectError)
    with socket.socket() as silent:  # accepts connections, never answers
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        url = f"http://127.0.0.1:{silent.getsockname()[1]}"
        with Client(url, timeout=0.3, cache_dir=False) as c, pytest.raises(Timeout):
            c.job(UNKNOWN)


def test_list_pages(client: Client, monkeypatch: pytest.MonkeyPatch) -> None:
    client.build(SUZANNE, depth=5)
    client.build(SUZANNE, depth=4)
    everything = client.list()
    assert len(everything) >= 2
    assert [item["id"] for item in client.list(limit=1)] == [everything[0]["id"]]
    finished = [item["finished_at"] for item in everything]
    assert finished == sorted(finished, reverse=True)
    monkeypatch.setattr(svdag._flows, "PAGE_SIZE", 1)
    assert [item["id"] for item in client.list()] == [item["id"] for item in everything]


def test_progress_bar(client: Client, capsys: pytest.CaptureFixture[str]) -> None:
    client.build(unique_obj("progress"), depth=5, timeout=120, progress=True)
    err = capsys.readouterr().err
    assert "100%" in err
    assert "done" in err


def test_a_malformed_download_is_a_format_error() -> None:
    # The reader is what guards the client: the server's bytes go through DAG().
    with pytest.raises(FormatError):
        DAG(b"SVDAG\r\n\x1a" + bytes(8))


# ----------------------------------------------------------------------------- CLI


def test_cli_submit_and_get(
    live: Live, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    out = tmp_path / "suzanne.svdag"
    code = svdag_main(["submit", str(SUZANNE), "--server", live.url, "-d", "5", "-o", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    dag = DAG.load(out)
    assert dag.depth == 5
    assert dag.voxels > 0
    job_id = captured.out.split("id ")[1].split()[0]
    assert len(job_id) == 64
    assert str(dag.voxels) in captured.out
    assert "100%" in captured.err  # the progress bar

    got = tmp_path / "got.svdag"
    assert svdag_main(["get", job_id, "--server", live.url, "-o", str(got)]) == 0
    assert got.read_bytes() == out.read_bytes()
    assert f"{got}: id {job_id}" in capsys.readouterr().out
    monkeypatch.chdir(tmp_path)
    assert svdag_main(["get", job_id, "--server", live.url, "-q"]) == 0
    assert (tmp_path / f"{job_id}.svdag").read_bytes() == out.read_bytes()
    assert capsys.readouterr().out == ""

    assert svdag_main(["submit", str(SUZANNE), "--server", live.url, "-d", "5", "--no-wait"]) == 0
    assert capsys.readouterr().out.strip() == job_id


def test_cli_errors(
    live: Live, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert svdag_main(["get", UNKNOWN, "--server", live.url, "-o", str(tmp_path / "x")]) == 1
    assert "404" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    bad = tmp_path / "bad.obj"
    bad.write_bytes(b"no vertices here\n" + unique_obj("cli")[-30:])
    code = svdag_main(["submit", str(bad), "--server", live.url, "-d", "5", "-q"])
    assert code == 1
    assert "failed" in capsys.readouterr().err.lower()
    assert svdag_main(["submit", str(tmp_path / "missing.obj"), "--server", live.url]) == 1
    assert "no mesh file" in capsys.readouterr().err
    with pytest.raises(SystemExit) as usage:
        svdag_main(["submit", str(SUZANNE), "--bounds", "1,2,3"])
    assert usage.value.code == 2


def _long_build(tag: str) -> bytes:
    """The bunny with a comment added: a build of its own that runs for seconds at depth 12."""
    bunny = mesh_path("stanford_bunny.obj").read_bytes()
    return bunny + f"\n# {tag} {time.time_ns()}\n".encode()


def test_cancel_and_delete(client: Client) -> None:
    job = client.build(_long_build("cancel"), depth=12, wait=False)
    cancelled = client.cancel(job.id)
    assert cancelled.status == "cancelled"
    assert cancelled.done
    with pytest.raises(BuildCancelled, match=job.id):
        job.wait(timeout=120)
    with pytest.raises(APIError) as twice:
        client.cancel(job.id)
    assert twice.value.status == 409
    with pytest.raises(NotFound):
        client.cancel(UNKNOWN)
    built = client.build(unique_obj("delete"), depth=5, wait=False)
    built.wait(timeout=300)
    client.delete(built.id)
    with pytest.raises(NotFound):
        client.dag(built.id)
    with pytest.raises(NotFound):
        client.delete(built.id)


def test_async_cancel_and_delete(live: Live, tmp_path: Path) -> None:
    async def run() -> None:
        async with AsyncClient(live.url, cache_dir=tmp_path / "cache") as aclient:
            job = await aclient.build(_long_build("async-cancel"), depth=12, wait=False)
            assert (await job.cancel()).status == "cancelled"
            built = await aclient.build(unique_obj("async-delete"), depth=5, wait=False)
            await built.wait(timeout=300)
            await aclient.delete(built.id)
            with pytest.raises(NotFound):
                await aclient.stats(built.id)

    asyncio.run(run())

"""Test rays in every build, ``POST /dag/{id}/rays`` and ``GET /dag/{id}/render.png``, on the
real service (uvicorn, workers, OpenCL)."""

from __future__ import annotations

import io
import json
import pickle
import struct
from typing import Any

import numpy as np
import pytest

from svdag import DAG
from svdag import colors as svdag_colors
from svdag import format as svdag_format
from svdag.grid import Grid
from svdag.voxel_order import depth_first_index
from svdag_service.builder.color_encode import ColorEncoder
from svdag_service.builder.mesh import load_triangles
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.storage.store import DagStore
from svdag_service.tracer import testrays
from svdag_service.tracer import tracing as trace
from svdag_service.worker.messages import BuildRequest
from svdag_service.worker.process import Builder
from svdag_service.worker.worker import rays_failure
from tests.live_service import MESHES, Service
from tests.trace.test_render import read_png
from tests.trace.test_testrays import STATS_KEYS

from .conftest import variant

PROBLEM = "application/problem+json"
NPY = "application/x-npy"
MAX_RAYS = 5000  # SVDAG_MAX_RAYS_PER_REQUEST of the session service
MAX_JSON = 100  # SVDAG_MAX_JSON_RAYS
UNKNOWN = "0" * 64


@pytest.fixture(scope="module")
def built(service: Service) -> dict[str, Any]:
    """A suzanne build at depth 6: ``{"id", "data" (the .svdag), "stats" (GET .../stats)}``."""
    r = service.upload(variant("suzanne.obj", "rays"), "suzanne.obj", depth=6)
    assert r.status_code in (200, 202), r.text
    job = service.wait_job(r.json()["id"])
    assert job["status"] == "done", job
    data = service.http.get(f"/dag/{job['id']}").content
    stats = service.http.get(f"/dag/{job['id']}/stats").json()
    return {"id": job["id"], "data": data, "stats": stats}


@pytest.fixture(scope="module")
def failed_id(service: Service) -> str:
    garbage = b"v 1 2 3\n" * 10000 + b"nothing here is a face\n"  # parsed by the worker
    r = service.upload(garbage, "big.obj", depth=5)
    job = service.wait_job(r.json()["id"])
    assert job["status"] == "failed"
    return str(job["id"])


def npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def rays_of(data: bytes, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random rays aimed at the DAG's grid, mesh coordinates, float32."""
    grid = Grid.from_header(svdag_format.decode(data).header)
    o, d = testrays.make_rays(grid, count, seed)
    return o.astype(np.float32), d.astype(np.float32)


def post_npy(service: Service, dag_id: str, body: bytes) -> Any:
    return service.http.post(f"/dag/{dag_id}/rays", content=body, headers={"content-type": NPY})


# ----------------------------------------------------------------------------- test rays


def test_every_build_traces_test_rays(built: dict[str, Any]) -> None:
    rays = built["stats"]["stats"]["rays"]
    assert set(rays) == STATS_KEYS
    assert rays["count"] == 20000  # SVDAG_TEST_RAYS of the tests
    assert rays["checked"] >= 10000
    assert rays["violations"] == 0
    assert 0.05 < rays["hit_fraction"] < 0.95
    assert rays["seconds"] > 0
    assert rays["mrays_per_s"] > 0
    # Voxels are hit no later than the mesh, by less than a few voxels (conservative).
    assert 0.0 <= rays["median_gap_voxels"] < 3.0
    # The rays are in the stats, not in the file: its header is the builder's alone.
    header = svdag_format.decode(built["data"]).header
    assert "rays" not in json.dumps(header)


def test_a_dag_missing_part_of_the_mesh_fails_its_test_rays(built: dict[str, Any]) -> None:
    """The worker's verdict on real test rays: a good DAG passes, one with half of its
    voxels dropped (what a voxelization bug would build) fails, naming the count."""
    triangles = load_triangles(MESHES / "suzanne.obj")
    good = testrays.check_build(built["data"], triangles, count=4000, sample=4000, seed=3)
    assert rays_failure({"rays": good}) is None
    assert rays_failure({}) is None  # no test rays traced: nothing to judge

    f = svdag_format.decode(built["data"])
    voxels = np.argwhere(DAG(built["data"]).to_dense())
    kept = voxels[np.random.default_rng(4).random(len(voxels)) < 0.5]
    thinned = svdag_format.encode(
        dag_from_voxels(kept, f.depth),
        voxels=len(kept),
        origin=tuple(f.header["grid"]["origin"]),
        voxel_size=f.header["grid"]["voxel_size"],
    )
    bad = testrays.check_build(thinned, triangles, count=4000, sample=4000, seed=3)
    assert bad["violations"] > 0
    message = rays_failure({"rays": bad})
    assert message is not None
    assert f"{bad['violations']} of {bad['checked']} rays" in message


def test_the_builder_answers_each_build_once(tmp_path: Any) -> None:
    """A real builder child: builds with and without test rays, and a failed build
    between them, each get their own answer (no reply left over for the next one)."""
    bad = tmp_path / "bad.obj"
    bad.write_bytes(b"v 1 2 3\nno faces\n")
    stages: list[str] = []

    def tick(stage: str, progress: float) -> bool:
        stages.append(stage)
        return True

    def request(path: Any, depth: int, rays: int) -> BuildRequest:
        return BuildRequest(
            path=str(path),
            file_type="obj",
            depth=depth,
            bounds=None,
            test_rays=rays,
            test_ray_sample=rays // 2,
        )

    builder = Builder(startup_timeout=600)
    try:
        first = builder.run(request(MESHES / "suzanne.obj", 4, 3000), 60, tick, 0.01)
        assert first.kind == "done", first.message
        assert first.stats["rays"]["count"] == 3000
        assert first.stats["rays"]["checked"] == 1500
        assert first.stats["rays"]["violations"] == 0
        failed = builder.run(request(bad, 4, 3000), 60, tick, 0.01)
        assert failed.kind == "error"
        assert "no triangles" in failed.message
        second = builder.run(request(MESHES / "suzanne.obj", 5, 0), 60, tick, 0.01)
        assert second.kind == "done", second.message
        assert svdag_format.decode(second.data).header["depth"] == 5
        assert "rays" not in second.stats  # SVDAG_TEST_RAYS=0: none traced
    finally:
        builder.stop()


# ----------------------------------------------------------------------------- rays


def test_npy_rays_answer_the_tracer(service: Service, built: dict[str, Any]) -> None:
    o, d = rays_of(built["data"], 3000, seed=11)
    r = post_npy(service, built["id"], npy(np.concatenate([o, d], axis=1)))
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == NPY
    out = np.load(io.BytesIO(r.content), allow_pickle=False)
    assert out.dtype == np.dtype([("t", "<f4"), ("voxel", "<i4", (3,))])
    assert out.shape == (3000,)
    # The same as this process's tracer on the downloaded file, bit for bit.
    t, voxel = trace.trace_rays(built["data"], o, d)
    np.testing.assert_array_equal(out["t"], t)
    np.testing.assert_array_equal(out["voxel"], voxel)
    hit = np.isfinite(out["t"])
    assert 0.05 < hit.mean() < 0.95
    assert np.all(out["voxel"][~hit] == -1)
    # Every voxel hit is set, and its box holds the hit point (grid coordinates).
    dag = DAG(built["data"])
    dense = dag.to_dense()
    v = out["voxel"][hit]
    assert dense[v[:, 0], v[:, 1], v[:, 2]].all()
    g = Grid.from_header(dag.header)
    point = (o[hit] + out["t"][hit, None] * d[hit] - np.asarray(g.origin)) / g.voxel_size
    assert np.all(point >= v - 1e-3)
    assert np.all(point <= v + 1 + 1e-3)


def test_npy_rays_big_endian_fortran_and_empty(service: Service, built: dict[str, Any]) -> None:
    o, d = rays_of(built["data"], 50, seed=12)
    rays = np.concatenate([o, d], axis=1)
    expect = np.load(io.BytesIO(post_npy(service, built["id"], npy(rays)).content))
    for variant_rays in (rays.astype(">f4"), np.asfortranarray(rays)):
        r = post_npy(service, built["id"], npy(variant_rays))
        assert r.status_code == 200, r.text
        np.testing.assert_array_equal(np.load(io.BytesIO(r.content)), expect)
    empty = post_npy(service, built["id"], npy(np.zeros((0, 6), dtype=np.float32)))
    assert empty.status_code == 200
    assert np.load(io.BytesIO(empty.content)).shape == (0,)


def test_json_rays_match_npy(service: Service, built: dict[str, Any]) -> None:
    o, d = rays_of(built["data"], 40, seed=13)
    o[0], d[0] = (0.0, 1e6, 0.0), (0.0, 1.0, 0.0)  # far away, pointing away: a miss
    d[1] = 0.0  # no direction: a miss
    body = {"origins": o.tolist(), "directions": d.tolist()}
    r = service.http.post(f"/dag/{built['id']}/rays", json=body)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/json"
    got = r.json()
    assert set(got) == {"t", "voxel"}
    assert len(got["t"]) == len(got["voxel"]) == 40
    assert got["t"][0] is None
    assert got["voxel"][0] is None
    assert got["t"][1] is None
    assert got["voxel"][1] is None
    ref = np.load(io.BytesIO(post_npy(service, built["id"], npy(np.c_[o, d])).content))
    for i in range(40):
        if np.isfinite(ref["t"][i]):
            assert got["voxel"][i] == ref["voxel"][i].tolist()
            assert got["t"][i] == pytest.approx(float(ref["t"][i]), rel=1e-5, abs=1e-6)
        else:
            assert got["t"][i] is None
            assert got["voxel"][i] is None
    assert any(t is not None for t in got["t"])


@pytest.fixture(scope="module")
def colored(service: Service, built: dict[str, Any]) -> dict[str, Any]:
    """The suzanne build with colours (a function of the voxel's position), as a version-2
    file put in the service's store: ``{"id", "data", "stream"}``."""
    f = svdag_format.decode(built["data"])
    ijk = np.concatenate(list(DAG(built["data"]).iter_voxels()))  # (the colours' order)
    rgb = np.stack([ijk[:, 0] * 4, 255 - ijk[:, 1] * 4, (ijk[:, 2] * 8) & 255], axis=1)
    encoder = ColorEncoder(0)
    encoder.add(rgb.astype(np.uint8))
    stream = encoder.finish()
    grid = f.header["grid"]
    data = svdag_format.encode(
        svdag_format.to_nodes(f), voxels=int(f.header["voxels"]),
        origin=tuple(grid["origin"]), voxel_size=grid["voxel_size"], colors=stream,
    )  # fmt: skip
    dag_id = "c0" * 32
    DagStore(service.data / "dags", service.data / "tmp").put(dag_id, data, {})
    return {"id": dag_id, "data": data, "stream": stream}


def test_rays_of_a_dag_with_colors_answer_them(service: Service, colored: dict[str, Any]) -> None:
    """A DAG with colours: the npy answer's records gain color u1 (3,), the JSON answer
    "color" lists (null for a miss), each hit's the host reader's colour of its voxel."""
    o, d = rays_of(colored["data"], 2000, seed=14)
    r = post_npy(service, colored["id"], npy(np.concatenate([o, d], axis=1)))
    assert r.status_code == 200, r.text
    out = np.load(io.BytesIO(r.content), allow_pickle=False)
    assert out.dtype == np.dtype([("t", "<f4"), ("voxel", "<i4", (3,)), ("color", "u1", (3,))])
    hit = np.isfinite(out["t"])
    assert 0.05 < hit.mean() < 0.95
    nodes = svdag_format.to_nodes(svdag_format.decode(colored["data"]))
    index = depth_first_index(nodes, out["voxel"][hit])
    want = svdag_colors.decode_at(colored["stream"], index)
    np.testing.assert_array_equal(out["color"][hit], want)
    assert not out["color"][~hit].any()
    body = {"origins": o[:50].tolist(), "directions": d[:50].tolist()}
    got = service.http.post(f"/dag/{colored['id']}/rays", json=body).json()
    assert set(got) == {"t", "voxel", "color"}
    for i in range(50):
        assert got["color"][i] == (out["color"][i].tolist() if hit[i] else None)


def test_rays_over_the_limit_are_413(service: Service, built: dict[str, Any]) -> None:
    ok = post_npy(service, built["id"], npy(np.zeros((MAX_RAYS, 6), dtype=np.float32)))
    assert ok.status_code == 200, ok.text
    over = post_npy(service, built["id"], npy(np.zeros((MAX_RAYS + 1, 6), dtype=np.float32)))
    assert over.status_code == 413, over.text
    assert over.headers["content-type"] == PROBLEM
    far_over = post_npy(service, built["id"], npy(np.zeros((20 * MAX_RAYS, 6), dtype=np.float32)))
    assert far_over.status_code == 413
    rows = [[0.0, 0.0, 0.0]] * (MAX_JSON + 1)
    js = service.http.post(f"/dag/{built['id']}/rays", json={"origins": rows, "directions": rows})
    assert js.status_code == 413, js.text
    assert js.json()["limit"] == MAX_JSON


def _bad_npy_bodies() -> dict[str, bytes]:
    good = np.zeros((4, 6), dtype=np.float32)
    nan, inf = good.copy(), good.copy()
    nan[2, 1] = np.nan
    inf[3, 5] = np.inf
    truncated = npy(good)[:-5]
    header_lies = bytearray(npy(good))
    header_lies = header_lies.replace(b"(4, 6)", b"(9, 6)")
    return {
        "float64": npy(good.astype(np.float64)),
        "float16": npy(good.astype(np.float16)),
        "int32": npy(good.astype(np.int32)),
        "shape (4, 5)": npy(good[:, :5]),
        "shape (24,)": npy(good.reshape(-1)),
        "shape (4, 6, 1)": npy(good.reshape(4, 6, 1)),
        "NaN": npy(nan),
        "inf": npy(inf),
        "garbage": b"these are not rays at all",
        "empty body": b"",
        "truncated": truncated,
        "header lies": bytes(header_lies),
        "pickled objects": npy(np.array([{"x": 1}, None], dtype=object)),
        "structured": npy(np.zeros(4, dtype=[("a", "<f4", (6,))])),
        "a pickle": pickle.dumps(good),
    }


@pytest.mark.parametrize("name", sorted(_bad_npy_bodies()))
def test_malformed_npy_rays_are_422(service: Service, built: dict[str, Any], name: str) -> None:
    r = post_npy(service, built["id"], _bad_npy_bodies()[name])
    assert r.status_code == 422, (name, r.text)
    assert r.headers["content-type"] == PROBLEM
    assert r.json()["detail"]


@pytest.mark.parametrize(
    "body",
    [
        b"{not json",
        b"[]",
        b'{"origins": [[0, 0, 0]]}',
        b'{"origins": [[0, 0, 0]], "directions": [[0, 0, 1], [0, 0, 1]]}',
        b'{"origins": [[0, 0]], "directions": [[0, 0, 1]]}',
        b'{"origins": [[0, 0, "a"]], "directions": [[0, 0, 1]]}',
        b'{"origins": [[0, 0, true]], "directions": [[0, 0, 1]]}',
        b'{"origins": [[0, 0, NaN]], "directions": [[0, 0, 1]]}',
        b'{"origins": [[0, 0, 0]], "directions": [[0, 0, Infinity]]}',
        b'{"origins": [[0, 0, 1e999]], "directions": [[0, 0, 1]]}',
        b'{"origins": "no", "directions": [[0, 0, 1]]}',
    ],
)
def test_malformed_json_rays_are_422(service: Service, built: dict[str, Any], body: bytes) -> None:
    r = service.http.post(
        f"/dag/{built['id']}/rays", content=body, headers={"content-type": "application/json"}
    )
    assert r.status_code == 422, (body, r.text)
    assert r.headers["content-type"] == PROBLEM


def test_rays_of_unknown_failed_or_untyped(
    service: Service, built: dict[str, Any], failed_id: str
) -> None:
    body = npy(np.zeros((1, 6), dtype=np.float32))
    assert post_npy(service, UNKNOWN, body).status_code == 404
    assert post_npy(service, "nope", body).status_code == 404
    failed = post_npy(service, failed_id, body)
    assert failed.status_code == 422
    assert failed.json()["job_status"] == "failed"
    text = service.http.post(
        f"/dag/{built['id']}/rays", content=b"1 2 3", headers={"content-type": "text/plain"}
    )
    assert text.status_code == 415
    assert text.headers["content-type"] == PROBLEM


# ----------------------------------------------------------------------------- renders


def png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def render_file(service: Service, dag_id: str, etag: str) -> Any:
    return service.data / "dags" / dag_id[:2] / dag_id / "renders" / f"{etag.strip(chr(34))}.png"


def test_render_defaults_and_cache(service: Service, built: dict[str, Any]) -> None:
    first = service.http.get(f"/dag/{built['id']}/render.png")
    assert first.status_code == 200, first.text
    assert first.headers["content-type"] == "image/png"
    assert first.headers["x-render-cache"] == "miss"
    assert png_size(first.content) == (640, 480)
    image = read_png(first.content)  # chunk CRCs, IHDR, IDAT
    assert image.shape == (480, 640, 3)
    # The DAG is in the picture: pixels unlike the corner's background, lit and shaded.
    background = image[0, 0].astype(int)
    subject = np.abs(image.astype(int) - background).sum(axis=2) > 30
    assert 0.02 < subject.mean() < 0.8
    assert len(np.unique(image[subject].reshape(-1, 3), axis=0)) > 20

    cached = render_file(service, built["id"], first.headers["etag"])
    assert cached.read_bytes() == first.content
    before = cached.stat()
    second = service.http.get(f"/dag/{built['id']}/render.png")
    assert second.status_code == 200
    assert second.headers["x-render-cache"] == "hit"
    assert second.content == first.content
    assert second.headers["etag"] == first.headers["etag"]
    after = cached.stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    again = service.http.get(
        f"/dag/{built['id']}/render.png", headers={"If-None-Match": first.headers["etag"]}
    )
    assert again.status_code == 304


def test_render_is_served_from_the_store(service: Service, built: dict[str, Any]) -> None:
    """A cache hit reads the stored file: what is stored there is what comes back."""
    params: dict[str, Any] = {"width": 32, "height": 24, "azimuth": 200, "shadows": "false"}
    first = service.http.get(f"/dag/{built['id']}/render.png", params=params)
    assert first.headers["x-render-cache"] == "miss"
    cached = render_file(service, built["id"], first.headers["etag"])
    marker = first.content + b"-served-from-the-store"
    cached.write_bytes(marker)
    second = service.http.get(f"/dag/{built['id']}/render.png", params=params)
    assert second.headers["x-render-cache"] == "hit"
    assert second.content == marker
    cached.unlink()
    third = service.http.get(f"/dag/{built['id']}/render.png", params=params)
    assert third.headers["x-render-cache"] == "miss"
    assert third.content == first.content  # deterministic


def test_render_parameters(service: Service, built: dict[str, Any]) -> None:
    params = {"width": 96, "height": 40, "azimuth": -30.5, "elevation": 60, "fov": 25, "ao": 4}
    r = service.http.get(f"/dag/{built['id']}/render.png", params=params)
    assert r.status_code == 200, r.text
    assert png_size(r.content) == (96, 40)
    other = service.http.get(
        f"/dag/{built['id']}/render.png", params={**params, "shadows": "false"}
    )
    assert other.status_code == 200
    assert other.headers["etag"] != r.headers["etag"]
    assert other.content != r.content
    # 30 and 30.0 are the same parameters: the same cached picture.
    a = service.http.get(f"/dag/{built['id']}/render.png", params={"width": 16, "fov": "30"})
    b = service.http.get(f"/dag/{built['id']}/render.png", params={"width": 16, "fov": "30.0"})
    assert a.headers["etag"] == b.headers["etag"]
    assert b.headers["x-render-cache"] == "hit"


@pytest.mark.parametrize(
    "params",
    [
        {"width": 4097},
        {"height": 5000},
        {"width": 0},
        {"height": -3},
        {"width": "wide"},
        {"elevation": 90.5},
        {"elevation": -91},
        {"fov": 0},
        {"fov": 180},
        {"fov": "nan"},
        {"azimuth": "inf"},
        {"azimuth": "nan"},
        {"ao": -1},
        {"ao": 17},  # SVDAG_RENDER_MAX_AO of the session service is 16
        {"width": 1024, "height": 1024, "ao": 1},  # 3.1M rays; SVDAG_RENDER_MAX_RAYS is 2M
        {"ao": 1.5},
        {"shadows": "maybe"},
    ],
)
def test_bad_render_parameters_are_422(
    service: Service, built: dict[str, Any], params: dict[str, Any]
) -> None:
    r = service.http.get(f"/dag/{built['id']}/render.png", params=params)
    assert r.status_code == 422, (params, r.text)
    assert r.headers["content-type"] == PROBLEM
    assert r.json()["detail"]


def test_render_of_unknown_or_failed(service: Service, failed_id: str) -> None:
    assert service.http.get(f"/dag/{UNKNOWN}/render.png").status_code == 404
    failed = service.http.get(f"/dag/{failed_id}/render.png")
    assert failed.status_code == 422
    assert "no triangles" in failed.json()["detail"]


def test_renders_count_toward_the_quota_and_go_with_the_dag(
    built: dict[str, Any], tmp_path: Any
) -> None:
    store = DagStore(tmp_path / "dags", tmp_path / "tmp")
    dag_id = "ab" * 32
    stored = store.put(dag_id, built["data"], {})
    assert store.entries()[0][1] == stored.size
    key = "0123456789abcdef" * 2
    png = b"\x89PNG\r\n\x1a\n" + b"x" * 1000
    assert store.put_render(dag_id, key, png)
    assert store.get_render(dag_id, key) == png
    assert store.renders(dag_id) == [key]
    assert store.entries()[0][1] == stored.size + len(png)
    assert store.total_bytes() == stored.size + len(png)
    assert list((tmp_path / "tmp").iterdir()) == []  # written through a renamed temp file
    with pytest.raises(ValueError, match="bad DAG id or render key"):
        store.render_path(dag_id, "../../escape")
    # Over a quota that only the render breaks: the DAG goes, its renders with it.
    store.max_bytes = stored.size + 10
    assert store.enforce_quota() == [dag_id]
    assert store.get_render(dag_id, key) is None
    assert not store.has(dag_id)
    assert not store.put_render(dag_id, key, png)  # no DAG, no render

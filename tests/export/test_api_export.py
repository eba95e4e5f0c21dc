"""``GET /dag/{id}/export/{format}`` on a live service: streamed, cached in the store."""

from __future__ import annotations

import hashlib
import io
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from svdag import DAG
from svdag.export import export_binvox, export_hashdag, export_hashdag_colors
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.storage.store import EXPORTS_DIR, DagStore
from tests.export.conftest import assert_same_voxels, read_vdb
from tests.live_service import Service

PROBLEM = "application/problem+json"


def stored_id(store: DagStore, dag: DAG) -> str:
    """Put ``dag`` in the store under an id of its own (the sha256 of its bytes)."""
    data = dag.to_bytes()
    dag_id = hashlib.sha256(data).hexdigest()
    store.put(dag_id, data, {})
    return dag_id


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    svc = Service(tmp_path_factory.mktemp("export-svc") / "data")
    try:
        svc.start_api()
        yield svc
    finally:
        svc.close()


@pytest.fixture(scope="module")
def store(service: Service) -> DagStore:
    return DagStore(service.data / "dags", service.data / "tmp")


@pytest.fixture(scope="module")
def ids(store: DagStore, random_dags: dict[str, DAG]) -> dict[str, str]:
    big = DAG.from_nodes(dag_from_voxels(np.array([[1, 2, 3], [2000, 7, 9]]), 11))
    dags = {"d5": random_dags["d5"], "colors": random_dags["d5-colors"], "d11": big}
    return {name: stored_id(store, dag) for name, dag in dags.items()}


def exported(fn: object, dag: DAG) -> bytes:
    buf = io.BytesIO()
    fn(dag, buf)  # type: ignore[operator]
    return buf.getvalue()


def fetched_vdb(
    service: Service, url: str, python: str, tmp_path: Path
) -> tuple[httpx.Response, dict[str, Any]]:
    """GET a VDB export (200 expected) and what OpenVDB reads in it (``read_vdb``)."""
    got = service.http.get(url, timeout=600)
    assert got.status_code == 200, got.text
    out = tmp_path / "got.vdb"
    out.write_bytes(got.content)
    return got, read_vdb(python, out, tmp_path)


def test_binvox_is_streamed_then_served_from_the_store(
    service: Service, store: DagStore, ids: dict[str, str], random_dags: dict[str, DAG]
) -> None:
    url = f"/dag/{ids['d5']}/export/binvox"
    first = service.http.get(url)
    assert first.status_code == 200, first.text
    assert first.headers["x-export-cache"] == "miss"
    assert first.content == exported(export_binvox, random_dags["d5"])
    assert first.headers["content-length"] == str(len(first.content))
    assert first.headers["content-disposition"] == f'attachment; filename="{ids["d5"]}.binvox"'
    again = service.http.get(url)
    assert again.headers["x-export-cache"] == "hit"
    assert again.content == first.content
    assert again.headers["etag"] == first.headers["etag"]
    cached = service.http.get(url, headers={"If-None-Match": first.headers["etag"]})
    assert cached.status_code == 304
    # In the store beside the DAG, counted toward the quota with it.
    files = list((store.entry_dir(ids["d5"]) / EXPORTS_DIR).iterdir())
    assert [f.read_bytes() for f in files] == [first.content]
    sizes = {dag_id: size for _, size, dag_id in store.entries()}
    assert sizes[ids["d5"]] == store.get(ids["d5"]).size + len(first.content)  # type: ignore[union-attr]


def test_hashdag_and_its_colours(
    service: Service, ids: dict[str, str], random_dags: dict[str, DAG]
) -> None:
    dag = random_dags["d5-colors"]
    got = service.http.get(f"/dag/{ids['colors']}/export/hashdag")
    assert got.status_code == 200
    assert got.content == exported(export_hashdag, dag)
    colors = service.http.get(f"/dag/{ids['colors']}/export/hashdag-colors")
    assert colors.status_code == 200
    assert colors.content == exported(export_hashdag_colors, dag)
    assert colors.headers["content-disposition"].endswith('.basic_dag.uncompressed_colors.bin"')


def test_vdb(
    openvdb_python: str,
    service: Service,
    ids: dict[str, str],
    random_dags: dict[str, DAG],
    tmp_path: Path,
) -> None:
    _, found = fetched_vdb(service, f"/dag/{ids['colors']}/export/vdb", openvdb_python, tmp_path)
    assert_same_voxels(found["density"], np.argwhere(random_dags["d5-colors"].to_dense()))
    assert {g["name"] for g in found["info"]} == {"density", "color"}


def test_vdb_levelset(
    openvdb_python: str,
    service: Service,
    ids: dict[str, str],
    random_dags: dict[str, DAG],
    tmp_path: Path,
) -> None:
    """vdb-levelset: one FloatGrid level set, negative exactly at the DAG's set voxels."""
    url = f"/dag/{ids['d5']}/export/vdb-levelset"
    got, found = fetched_vdb(service, url, openvdb_python, tmp_path)
    assert got.headers["content-disposition"].endswith('.surface.vdb"')
    (grid,) = found["info"]
    assert (grid["name"], grid["class"]) == ("surface", "level set")
    dense = random_dags["d5"].to_dense()
    voxels, values = found["surface"], found["surface_values"]
    inside = np.all((voxels >= 0) & (voxels < dense.shape[0]), axis=1)
    assert np.all(values[~inside] > 0)
    np.testing.assert_array_equal(values[inside] < 0, dense[tuple(voxels[inside].T)])


@pytest.mark.parametrize(
    ("name", "fmt", "status", "words"),
    [
        ("d11", "binvox", 422, "above the largest it exports, 1024^3"),
        ("d5", "hashdag-colors", 404, "has no colours"),
        ("d5", "obj", 422, "vdb"),
        ("missing", "binvox", 404, "no DAG with id"),
    ],
)
def test_refusals_are_problems(
    service: Service, ids: dict[str, str], name: str, fmt: str, status: int, words: str
) -> None:
    dag_id = ids.get(name, "0" * 64)
    got = service.http.get(f"/dag/{dag_id}/export/{fmt}")
    assert got.status_code == status
    assert got.headers["content-type"] == PROBLEM
    assert words in got.text


def test_openapi_declares_the_formats_and_limits(service: Service) -> None:
    doc = service.http.get("/openapi.json").json()
    op = doc["paths"]["/dag/{dag_id}/export/{format}"]["get"]
    fmt = next(p for p in op["parameters"] if p["name"] == "format")
    assert fmt["schema"]["enum"] == ["vdb", "vdb-levelset", "hashdag", "hashdag-colors", "binvox"]
    assert op["x-limits"]["binvox_max_resolution"] == 1024
    assert op["x-limits"]["max_bytes"] > 0
    length = op["responses"]["200"]["headers"]["Content-Length"]["schema"]
    assert length["maximum"] == op["x-limits"]["max_bytes"]


def test_exports_need_the_read_scope(tmp_path: Path, random_dags: dict[str, DAG]) -> None:
    data = tmp_path / "data"
    keys = {}
    for name, scopes in (("reader", "read"), ("builder", "build")):
        done = subprocess.run(
            [sys.executable, "-m", "svdag.cli", "keys", "--data", str(data), "add", name,
             "--scopes", scopes],
            capture_output=True, text=True, timeout=120, check=True,
        )  # fmt: skip
        keys[name] = done.stdout.strip()
    svc = Service(data)
    try:
        svc.start_api()
        dag_id = stored_id(DagStore(data / "dags", data / "tmp"), random_dags["d3"])
        url = f"/dag/{dag_id}/export/hashdag"
        assert svc.http.get(url).status_code == 401
        reader = svc.http.get(url, headers={"Authorization": f"Bearer {keys['reader']}"})
        assert reader.status_code == 200
        builder = svc.http.get(url, headers={"Authorization": f"Bearer {keys['builder']}"})
        assert builder.status_code == 403
    finally:
        svc.close()


def test_store_keeps_exports_with_their_dag(tmp_path: Path, random_dags: dict[str, DAG]) -> None:
    store = DagStore(tmp_path / "dags", tmp_path / "tmp")
    dag_id = stored_id(store, random_dags["d3"])
    size = store.get(dag_id).size  # type: ignore[union-attr]
    paths = []
    for i in range(3):
        part = store.tmp_dir / f"part-{i}"
        part.write_bytes(b"x" * (10 + i))
        key = f"{i:016x}"
        paths.append(store.put_export(dag_id, key, "basic_dag.dag.bin", part, keep=2))
        assert not part.exists()
    assert [p is not None and p.is_file() for p in paths] == [False, True, True]  # oldest gone
    assert store.entries()[0][1] == size + 11 + 12
    with pytest.raises(ValueError, match="bad DAG id"):
        store.export_path(dag_id, "0" * 16, "../x")
    store.max_bytes = size
    assert store.enforce_quota() == [dag_id]
    assert not store.entry_dir(dag_id).exists()
    part = store.tmp_dir / "late"
    part.write_bytes(b"y")
    assert store.put_export(dag_id, "1" * 16, "vdb", part) is None  # no DAG, no export


def test_export_limits_are_settings_declared_in_openapi(
    tmp_path: Path, random_dags: dict[str, DAG]
) -> None:
    """SVDAG_EXPORT_* change what the API refuses, and the OpenAPI document says so."""
    data = tmp_path / "data"
    env = {
        "SVDAG_EXPORT_MAX_BYTES": "100",
        "SVDAG_EXPORT_MAX_DAG_BYTES": "5000000",
        "SVDAG_EXPORT_MAX_SECONDS": "12.5",
        "SVDAG_EXPORT_BINVOX_MAX_RESOLUTION": "16",
    }
    svc = Service(data, env)
    try:
        svc.start_api()
        doc = svc.http.get("/openapi.json").json()
        op = doc["paths"]["/dag/{dag_id}/export/{format}"]["get"]
        assert op["x-limits"] == {
            "max_bytes": 100,
            "max_dag_bytes": 5000000,
            "binvox_max_resolution": 16,
            "vdb_max_seconds": 12.5,
        }
        assert op["responses"]["200"]["headers"]["Content-Length"]["schema"]["maximum"] == 100
        store = DagStore(data / "dags", data / "tmp")
        d5 = stored_id(store, random_dags["d5"])
        binvox = svc.http.get(f"/dag/{d5}/export/binvox")
        assert binvox.status_code == 422
        assert "SVDAG_EXPORT_BINVOX_MAX_RESOLUTION" in binvox.text
        d3 = stored_id(store, random_dags["d3"])
        hashdag = svc.http.get(f"/dag/{d3}/export/hashdag")
        assert hashdag.status_code == 422
        assert "SVDAG_EXPORT_MAX_BYTES" in hashdag.text
    finally:
        svc.close()

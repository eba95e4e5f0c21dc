"""Voxel grids through the live service: ``POST /build`` of a ``.binvox``, a ``.vdb`` and an
ooc_svo_builder octree zip gives the grid's own voxels; bad grids get a clear 4xx."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import trimesh
from numpy.typing import NDArray

from svdag import DAG
from svdag import format as svdag_format
from svdag.export import MissingDependency, export_binvox, export_vdb, find_openvdb_python
from svdag_service.builder.reduce import dag_from_voxels
from tests.live_service import Service
from tests.paths import OCTREES

PROBLEM = "application/problem+json"
ORIGIN = (-1.5, 0.25, 3.0)
SIZE = 0.125


def assert_problem(r: httpx.Response, status: int, *words: str) -> None:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    detail = r.json()["detail"]
    for word in words:
        assert word in detail, detail


def random_dag(depth: int, seed: int, fill: float = 0.2) -> DAG:
    """A DAG of random voxels (and one full 8^3 block) at ORIGIN, voxel size SIZE."""
    rng = np.random.default_rng(seed)
    n = 1 << depth
    dense = rng.random((n, n, n)) < fill
    dense[:8, :8, :8] = True
    ijk = np.argwhere(dense)
    nodes = dag_from_voxels(ijk, depth)
    return DAG(svdag_format.encode(nodes, voxels=len(ijk), origin=ORIGIN, voxel_size=SIZE))


def built(service: Service, content: bytes, filename: str, **fields: Any) -> DAG:
    r = service.upload(content, filename, **fields)
    assert r.status_code in (200, 202), r.text
    job = service.wait_job(r.json()["id"])
    assert job["status"] == "done", job
    return DAG(service.http.get(f"/dag/{job['id']}").content)


def set_voxels(dag: DAG) -> NDArray[np.int64]:
    return np.argwhere(dag.to_dense())


def test_a_binvox_written_by_trimesh_builds_its_voxels(service: Service) -> None:
    rng = np.random.default_rng(7)
    dense = rng.random((32, 32, 32)) < 0.25
    grid = trimesh.voxel.VoxelGrid(dense)
    data = bytes(trimesh.exchange.binvox.export_binvox(grid))
    dag = built(service, data, "random.binvox")
    assert dag.depth == 5
    assert dag.voxels == int(dense.sum())
    np.testing.assert_array_equal(dag.to_dense(), dense)
    stats = service.http.get(f"/dag/{dag_id(service, data, 'random.binvox')}/stats").json()
    assert "triangles" not in stats["stats"]


def dag_id(service: Service, content: bytes, filename: str, **fields: Any) -> str:
    """The build id of an upload already built (a second POST answers 200 with it)."""
    r = service.upload(content, filename, **fields)
    assert r.status_code == 200, r.text
    job_id: str = r.json()["id"]
    return job_id


def test_a_binvox_export_comes_back_voxel_for_voxel(service: Service) -> None:
    source = random_dag(5, seed=1)
    out = io.BytesIO()
    export_binvox(source, out)
    dag = built(service, out.getvalue(), "export.binvox")
    assert dag.depth == source.depth
    assert dag.grid.origin == pytest.approx(ORIGIN, abs=1e-12)
    assert dag.grid.voxel_size == pytest.approx(SIZE, rel=1e-12)
    np.testing.assert_array_equal(set_voxels(dag), set_voxels(source))


def test_a_larger_depth_puts_the_grid_in_the_low_corner(service: Service) -> None:
    source = random_dag(4, seed=2)
    out = io.BytesIO()
    export_binvox(source, out)
    dag = built(service, out.getvalue(), "corner.binvox", depth=6)
    assert dag.depth == 6
    assert dag.grid.voxel_size == pytest.approx(SIZE, rel=1e-12)
    np.testing.assert_array_equal(set_voxels(dag), set_voxels(source))


def _binvox(dims: tuple[int, int, int], dense: NDArray[np.bool_]) -> bytes:
    """A binvox file of ``dense`` ((NX, NY, NZ) bool), written here from its layout."""
    flat = dense.transpose(0, 2, 1).reshape(-1)  # index = x NZ NY + z NY + y
    pairs: list[int] = []
    i = 0
    while i < flat.size:
        j = i
        while j < flat.size and j - i < 255 and flat[j] == flat[i]:
            j += 1
        pairs += [int(flat[i]), j - i]
        i = j
    head = f"#binvox 1\ndim {dims[0]} {dims[1]} {dims[2]}\ntranslate 0 0 0\nscale 1\ndata\n"
    return head.encode() + bytes(pairs)


def test_a_box_shaped_binvox_builds_in_the_cube_around_it(service: Service) -> None:
    rng = np.random.default_rng(3)
    dense = rng.random((5, 9, 3)) < 0.5
    dag = built(service, _binvox((5, 9, 3), dense), "box.binvox")
    assert dag.depth == 4
    assert dag.grid.voxel_size == pytest.approx(1 / 9)
    np.testing.assert_array_equal(set_voxels(dag), np.argwhere(dense))


@pytest.fixture(scope="module")
def openvdb() -> str:
    try:
        return find_openvdb_python()
    except MissingDependency as exc:
        pytest.skip(f"no OpenVDB Python module here (make setup installs it): {exc}")


def test_a_vdb_export_comes_back_voxel_for_voxel(
    service: Service, openvdb: str, tmp_path: Path
) -> None:
    source = random_dag(6, seed=4, fill=0.05)
    path = tmp_path / "export.vdb"
    export_vdb(source, path)
    dag = built(service, path.read_bytes(), "export.vdb")
    assert dag.depth == source.depth
    assert dag.grid.origin == pytest.approx(ORIGIN, abs=1e-12)
    assert dag.grid.voxel_size == pytest.approx(SIZE, rel=1e-12)
    np.testing.assert_array_equal(set_voxels(dag), set_voxels(source))


def octree_zip(name: str, *, skip: str = "", nodes: bytes | None = None) -> bytes:
    """A zip of the shared octree ``name`` (``skip``: an extension left out; ``nodes``:
    other bytes for its .octreenodes)."""
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for ext in (".octree", ".octreenodes", ".octreedata"):
            if ext == skip:
                continue
            data = (OCTREES / f"{name}{ext}").read_bytes()
            z.writestr(
                f"{name}/{name}{ext}",
                nodes if nodes is not None and ext == ".octreenodes" else data,
            )
    return out.getvalue()


@pytest.mark.parametrize("name", ["stanford_bunny64_1", "adis16480128_1"])
def test_an_octree_zip_builds_the_expected_dag(service: Service, name: str) -> None:
    expected = json.loads((OCTREES / f"{name}.expected.json").read_text())
    dag = built(service, octree_zip(name), f"{name}.zip")
    assert dag.resolution == expected["gridlength"]
    assert dag.voxels == expected["voxels"]
    assert list(dag.nodes.level_nodes()) == expected["dag_nodes_per_level"]
    assert dag.grid.origin == (0.0, 0.0, 0.0)
    assert dag.grid.voxel_size == 1.0


def _shared_children() -> bytes:
    """Octree records whose root's eight children are one record (a tree is no DAG)."""
    record = np.dtype([("data", "<u8"), ("base", "<u8"), ("offsets", "i1", (8,))])
    nodes = np.zeros(8, dtype=record)
    for i in range(1, 8):
        nodes[i]["base"] = i - 1
        nodes[i]["offsets"] = 0
    nodes[0]["data"] = 1
    nodes[0]["offsets"] = -1
    return nodes.tobytes()


def _octree_header(gridlength: int, n_nodes: int) -> bytes:
    return f"#octreeheader 1\ngridlength {gridlength}\nn_nodes {n_nodes}\nn_data 2\nEND\n".encode()


def _zip(files: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        for name, data in files.items():
            z.writestr(name, data)
    return out.getvalue()


BAD_GRIDS: list[tuple[bytes, str, int, list[str]]] = [
    (
        b"#binvox 2\ndim 4 4 4\ntranslate 0 0 0\nscale 1\ndata\n\x00\x40",
        "v.binvox",
        422,
        ["version"],
    ),
    (b"#binvox 1\ndim 4 4 4\ntranslate 0 0 0\ndata\n\x00\x40", "s.binvox", 422, ["scale"]),
    (
        b"#binvox 1\ndim 4 4 4\ntranslate 0 0 0\nscale 1\ndata\n\x00\x3f",
        "r.binvox",
        422,
        ["cover 63", "64"],
    ),
    (
        b"#binvox 1\ndim 4 4 4\ntranslate 0 0 0\nscale 1\ndata\n\x02\x40",
        "b.binvox",
        422,
        ["run value"],
    ),
    (b"#binvox 1\ndim 4 4 4\ntranslate 0 0 0\nscale 1\ndata\n\x00", "o.binvox", 422, ["odd"]),
    (
        b"#binvox 1\ndim 999999 4 4\ntranslate 0 0 0\nscale 1\ndata\n\x00\x40",
        "d.binvox",
        413,
        ["SVDAG_MAX_DEPTH"],
    ),
    (b"#binvox 1\nno data line", "n.binvox", 422, ["data"]),
    (b" BDV\0\0\0\0" + b"\x07" * 64, "junk.vdb", 422, ["OpenVDB"]),
    (_zip({"a.octree": _octree_header(64, 3)}), "lone.zip", 422, ["a.octreenodes"]),
    (
        _zip(
            {
                "a.octree": b"#octreeheader 1\ngridlength 60\nn_nodes 1\nn_data 1\nEND\n",
                "a.octreenodes": bytes(24),
            }
        ),
        "g.zip",
        422,
        ["power of two"],
    ),
    (
        _zip({"a.octree": _octree_header(4, 9), "a.octreenodes": bytes(24)}),
        "n.zip",
        422,
        ["9 nodes need 216"],
    ),
    (
        _zip({"a.octree": _octree_header(1 << 20, 1), "a.octreenodes": bytes(24)}),
        "deep.zip",
        413,
        ["SVDAG_MAX_DEPTH"],
    ),
    (
        _zip({"a.octree": _octree_header(256, 8), "a.octreenodes": _shared_children()}),
        "shared.zip",
        422,
        ["more than one node"],
    ),
    (
        _zip({"a.octree": _octree_header(4, 1), "a.octreenodes": bytes(24), "m.obj": b"v 0 0 0\n"}),
        "both.zip",
        422,
        ["both"],
    ),
    (b"#octreeheader 1\n", "model.octree", 422, ["in one .zip"]),
]


@pytest.mark.parametrize(("content", "filename", "status", "words"), BAD_GRIDS)
def test_bad_grids_are_refused_at_upload(
    service: Service, content: bytes, filename: str, status: int, words: list[str]
) -> None:
    if filename.endswith(".vdb"):
        try:
            find_openvdb_python()
        except MissingDependency:
            pytest.skip("no OpenVDB Python module here")
    assert_problem(service.upload(content, filename), status, *words)


def _export_bytes(dag: DAG) -> bytes:
    out = io.BytesIO()
    export_binvox(dag, out)
    return out.getvalue()


@pytest.mark.parametrize(
    ("fields", "words"),
    [
        ({"depth": "4"}, ["depth 4 is too small", "needs 5"]),
        ({"bounds": "0,0,0,1"}, ["bounds apply to meshes"]),
        ({"colors": "true"}, ["colors apply to meshes"]),
    ],
)
def test_mesh_options_and_small_depths_are_422_for_a_grid(
    service: Service, fields: dict[str, str], words: list[str]
) -> None:
    data = _export_bytes(random_dag(5, seed=5))
    assert_problem(service.upload(data, "g.binvox", **fields), 422, *words)


def test_a_large_bad_grid_fails_its_build_with_the_reason(service: Service) -> None:
    """Above SVDAG_CHECK_UPLOAD_MAX_BYTES (64 KiB here) only the header is read at upload;
    the build reads the rest and fails, saying what is wrong."""
    head = b"#binvox 1\ndim 128 128 128\ntranslate 0 0 0\nscale 1\ndata\n"
    runs = bytes([0, 255, 1, 255]) * 20000  # 10.2 M voxels of a 2.1 M grid
    r = service.upload(head + runs, "long.binvox")
    assert r.status_code == 202, r.text
    job = service.wait_job(r.json()["id"])
    assert job["status"] == "failed"
    assert "binvox runs cover" in job["error"], job

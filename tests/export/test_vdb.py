"""VDB exports read back by OpenVDB's own Python module: the DAG's voxels and transform."""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from svdag import DAG
from svdag.export import MissingDependency, export_vdb, find_openvdb_python
from svdag.export.vdb import GRID_NAME, PYTHON_ENV
from tests.export.conftest import ORIGIN, SIZE, assert_same_voxels, paint, read_vdb


def check(found: dict[str, object], dag: DAG) -> None:
    """One BoolGrid of the DAG's voxels, with its transform."""
    info = found["info"]
    assert isinstance(info, list)
    grid = next(g for g in info if g["name"] == GRID_NAME)
    assert grid["type"] == "bool"
    assert grid["active"] == dag.voxels
    s = dag.grid.voxel_size
    assert grid["voxel_size"] == pytest.approx([s] * 3, rel=1e-12)
    assert grid["index_origin"] == pytest.approx([o + s / 2 for o in dag.grid.origin], abs=1e-12)
    assert grid["metadata"]["svdag_depth"] == dag.depth
    voxels = found[GRID_NAME]
    assert isinstance(voxels, np.ndarray)
    assert_same_voxels(voxels, np.argwhere(dag.to_dense()))


@pytest.mark.parametrize("name", ["d2", "d3", "d5", "d7", "full-d5", "empty-d4"])
def test_random_grids_round_trip(
    openvdb_python: str, random_dags: dict[str, DAG], name: str, tmp_path: Path
) -> None:
    dag = random_dags[name]
    out = tmp_path / f"{name}.vdb"
    export_vdb(dag, out)
    found = read_vdb(openvdb_python, out, tmp_path)
    check(found, dag)
    assert [g["name"] for g in found["info"]] == [GRID_NAME]
    if name == "full-d5":  # one tile, no leaf node: built sparsely
        assert found["info"][0]["leaves"] == 0
    assert ORIGIN[0] + SIZE / 2 == pytest.approx(found["info"][0]["index_origin"][0])


def test_the_mesh_round_trips(openvdb_python: str, mesh_dag: DAG, tmp_path: Path) -> None:
    out = tmp_path / "bunny.vdb"
    export_vdb(mesh_dag, out)
    check(read_vdb(openvdb_python, out, tmp_path), mesh_dag)


def test_colours_are_a_vec3s_grid(
    openvdb_python: str, random_dags: dict[str, DAG], tmp_path: Path
) -> None:
    dag = random_dags["d5-colors"]
    out = tmp_path / "colors.vdb"
    export_vdb(dag, out)
    found = read_vdb(openvdb_python, out, tmp_path)
    check(found, dag)
    color = next(g for g in found["info"] if g["name"] == "color")
    assert color["type"] == "vec3s"
    voxels, values = found["color"], found["color_values"]
    assert_same_voxels(voxels, np.argwhere(dag.to_dense()))  # black voxels active too
    expected = paint(voxels).astype(np.float32) / np.float32(255)
    np.testing.assert_allclose(values, expected, rtol=0, atol=1e-7)
    assert np.any(np.all(values == 0, axis=1))  # some painted black


def test_a_file_object_gets_a_vdb(
    openvdb_python: str, random_dags: dict[str, DAG], tmp_path: Path
) -> None:
    buf = io.BytesIO()
    export_vdb(random_dags["d5"], buf)
    out = tmp_path / "from-buffer.vdb"
    out.write_bytes(buf.getvalue())
    check(read_vdb(openvdb_python, out, tmp_path), random_dags["d5"])


@pytest.fixture
def no_openvdb(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setenv(PYTHON_ENV, "/nonexistent/python3")
    find_openvdb_python.cache_clear()
    yield
    find_openvdb_python.cache_clear()


@pytest.mark.usefixtures("no_openvdb")
def test_without_the_module_the_message_names_the_package(
    random_dags: dict[str, DAG], tmp_path: Path
) -> None:
    with pytest.raises(MissingDependency, match=r"python3-openvdb .*apt-get install"):
        export_vdb(random_dags["d3"], tmp_path / "x.vdb")
    assert list(tmp_path.iterdir()) == []

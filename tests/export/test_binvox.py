"""binvox exports read back by trimesh and by the binvox package: the DAG's voxels exactly."""

from __future__ import annotations

import io
from pathlib import Path

import binvox
import numpy as np
import pytest
import trimesh.exchange.binvox as trimesh_binvox

from svdag import DAG
from svdag.export import ExportTooLarge, export_binvox
from svdag.export.binvox import binvox_bytes_bound
from svdag_service.builder.reduce import dag_from_voxels
from tests.export.conftest import ORIGIN, SIZE

NAMES = ["d2", "d3", "d5", "d7", "d5-colors", "full-d5", "empty-d4"]


def read_both(path: Path) -> tuple[np.ndarray, np.ndarray, binvox.Binvox]:
    """The grid as trimesh and as the binvox package read it, indexed [x, y, z]."""
    with open(path, "rb") as f:
        by_trimesh = trimesh_binvox.load_binvox(f).encoding.dense
    model = binvox.Binvox.read(str(path), "dense")
    return by_trimesh, model.data, model


@pytest.mark.parametrize("name", NAMES)
def test_random_grids_round_trip(random_dags: dict[str, DAG], name: str, tmp_path: Path) -> None:
    dag = random_dags[name]
    out = tmp_path / f"{name}.binvox"
    export_binvox(dag, out)
    dense = dag.to_dense()
    by_trimesh, by_binvox, model = read_both(out)
    np.testing.assert_array_equal(by_trimesh, dense)
    np.testing.assert_array_equal(by_binvox, dense)
    assert model.dims == [dag.resolution] * 3
    assert model.translate == list(ORIGIN)
    assert model.scale == SIZE * dag.resolution
    assert out.stat().st_size <= binvox_bytes_bound(dag)


def test_the_mesh_round_trips(mesh_dag: DAG, tmp_path: Path) -> None:
    out = tmp_path / "bunny.binvox"
    export_binvox(mesh_dag, out)
    by_trimesh, by_binvox, model = read_both(out)
    dense = mesh_dag.to_dense()
    np.testing.assert_array_equal(by_trimesh, dense)
    np.testing.assert_array_equal(by_binvox, dense)
    assert model.translate == list(mesh_dag.grid.origin)
    assert model.scale == pytest.approx(mesh_dag.grid.voxel_size * mesh_dag.resolution, rel=0)


def test_a_file_object_gets_the_same_bytes(random_dags: dict[str, DAG], tmp_path: Path) -> None:
    dag = random_dags["d5"]
    export_binvox(dag, tmp_path / "a.binvox")
    buf = io.BytesIO()
    export_binvox(dag, buf)
    assert buf.getvalue() == (tmp_path / "a.binvox").read_bytes()


def test_above_1024_cubed_is_refused(tmp_path: Path) -> None:
    voxels = np.array([[0, 0, 0], [2047, 5, 1000]])
    dag = DAG.from_nodes(dag_from_voxels(voxels, 11))
    out = tmp_path / "big.binvox"
    with pytest.raises(ExportTooLarge, match=r"2048\^3 grid \(depth 11\).*1024\^3"):
        export_binvox(dag, out)
    assert list(tmp_path.iterdir()) == []


def test_a_limit_leaves_no_file(random_dags: dict[str, DAG], tmp_path: Path) -> None:
    out = tmp_path / "small.binvox"
    with pytest.raises(ExportTooLarge, match="limit of 100 bytes"):
        export_binvox(random_dags["d7"], out, limit=100)
    assert list(tmp_path.iterdir()) == []

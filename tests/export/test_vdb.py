"""VDB exports read back by OpenVDB's own Python module: the DAG's voxels and transform."""

from __future__ import annotations

import io
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from svdag import DAG
from svdag.export import MissingDependency, export_vdb, find_openvdb_python
from svdag.export.vdb import GRID_NAME, HALF_WIDTH, LEVEL_SET_NAME, PYTHON_ENV
from tests.export.conftest import (
    ORIGIN,
    SIZE,
    assert_same_voxels,
    dag_of,
    paint,
    random_dense,
    read_vdb,
)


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
def test_without_the_module_a_level_set_names_the_package(
    random_dags: dict[str, DAG], tmp_path: Path
) -> None:
    with pytest.raises(MissingDependency, match=r"python3-openvdb .*apt-get install"):
        export_vdb(random_dags["d3"], tmp_path / "x.vdb", level_set=True)
    assert list(tmp_path.iterdir()) == []


def test_the_voxels_need_no_openvdb_to_be_written(
    openvdb_python: str,
    random_dags: dict[str, DAG],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The bool and colour grids are written by svdag itself (read back by OpenVDB)."""
    dag = random_dags["d5-colors"]
    with monkeypatch.context() as patch:
        patch.setenv(PYTHON_ENV, "/nonexistent/python3")
        find_openvdb_python.cache_clear()
        export_vdb(dag, tmp_path / "x.vdb")
    find_openvdb_python.cache_clear()
    found = read_vdb(openvdb_python, tmp_path / "x.vdb", tmp_path)
    check(found, dag)
    assert sorted(g["name"] for g in found["info"]) == sorted([GRID_NAME, "color"])


PAD = 4  # voxels around the grid the band may reach: more than HALF_WIDTH


def _beside(solid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The solid voxels with an empty face neighbour, and the empty ones with a solid one
    (``solid``'s border is empty: the rolls' wrap-around adds nothing)."""
    near_empty = np.zeros_like(solid)
    near_solid = np.zeros_like(solid)
    for axis in range(3):
        for step in (1, -1):
            rolled = np.roll(solid, step, axis=axis)
            near_empty |= ~rolled
            near_solid |= rolled
    return solid & near_empty, ~solid & near_solid


def _shapes() -> dict[str, np.ndarray]:
    """A ball joined to a box, a box with an enclosed cavity, random voxels, the full grid,
    nothing."""
    i, j, k = np.indices((32, 32, 32))
    ball = (i - 12) ** 2 + (j - 14) ** 2 + (k - 13) ** 2 <= 81
    box = (i >= 18) & (i < 30) & (j >= 3) & (j < 9) & (k >= 5) & (k < 27)
    hollow = np.zeros((32, 32, 32), dtype=bool)
    hollow[4:20, 6:22, 8:24] = True
    hollow[9:15, 11:17, 13:19] = False
    return {
        "ball-and-box": ball | box,
        "hollow": hollow,
        "random": random_dense(5, 5, 0.4),
        "full": np.ones((16, 16, 16), dtype=bool),
        "empty": np.zeros((16, 16, 16), dtype=bool),
    }


@pytest.mark.parametrize("name", ["ball-and-box", "hollow", "random", "full", "empty"])
def test_a_level_set_has_the_voxels_surface(openvdb_python: str, name: str, tmp_path: Path) -> None:
    """A FloatGrid level set of the DAG's transform: negative exactly at the set voxels;
    active within HALF_WIDTH voxels of the boundary; half a voxel from it beside every
    face (-s/2 in, +s/2 out), and the exact distance to the nearest box elsewhere."""
    dense = _shapes()[name]
    dag = dag_of(dense)
    out = tmp_path / f"{name}.vdb"
    export_vdb(dag, out, level_set=True)
    found = read_vdb(openvdb_python, out, tmp_path)
    (grid,) = found["info"]
    s = dag.grid.voxel_size
    assert (grid["name"], grid["type"], grid["class"]) == (LEVEL_SET_NAME, "float", "level set")
    assert grid["background"] == pytest.approx(HALF_WIDTH * s)
    assert grid["voxel_size"] == pytest.approx([s] * 3, rel=1e-12)
    assert grid["index_origin"] == pytest.approx([o + s / 2 for o in dag.grid.origin], abs=1e-12)
    voxels = found[LEVEL_SET_NAME].reshape(-1, 3)
    values = found[f"{LEVEL_SET_NAME}_values"].reshape(-1)
    solid = np.pad(dense, PAD)
    inside_pad = np.all((voxels >= -PAD) & (voxels < dag.resolution + PAD), axis=1)
    assert inside_pad.all(), "the band reaches further than HALF_WIDTH voxels"
    np.testing.assert_array_equal(values < 0, solid[tuple((voxels + PAD).T)])
    assert np.all(np.abs(values) < HALF_WIDTH * s)
    index = {tuple(v): i for i, v in enumerate(voxels.tolist())}
    for band, sign in zip(_beside(solid), (-1, 1), strict=True):
        rows = [index.get(tuple(v), -1) for v in (np.argwhere(band) - PAD).tolist()]
        if rows:
            assert min(rows) >= 0, "a voxel beside the surface is not in the band"
            np.testing.assert_allclose(values[rows], sign * s / 2, rtol=1e-5)
    if voxels.shape[0]:
        pick = np.random.default_rng(0).choice(voxels.shape[0], 200)
        for row in pick.tolist():
            assert values[row] == pytest.approx(_distance(solid, voxels[row] + PAD) * s, rel=1e-5)


def _distance(solid: np.ndarray, voxel: np.ndarray) -> float:
    """The signed distance from ``voxel``'s centre to the boundary of ``solid``'s boxes,
    voxel sizes, by brute force."""
    other = np.argwhere(solid != solid[tuple(voxel)])
    gaps = np.maximum(np.abs(other - voxel) - 0.5, 0.0)
    d = float(np.sqrt((gaps**2).sum(axis=1)).min())
    return -d if solid[tuple(voxel)] else d


def test_the_level_set_cli(
    openvdb_python: str, random_dags: dict[str, DAG], tmp_path: Path
) -> None:
    source = tmp_path / "d5.svdag"
    source.write_bytes(random_dags["d5"].to_bytes())
    out = tmp_path / "d5.vdb"
    done = subprocess.run(
        [sys.executable, "-m", "svdag.cli", "export", str(source), "--to", "vdb",
         "--level-set", "--half-width", "2", "-o", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    (grid,) = read_vdb(openvdb_python, out, tmp_path)["info"]
    assert grid["class"] == "level set"
    assert grid["background"] == pytest.approx(2 * random_dags["d5"].grid.voxel_size)
    wrong = subprocess.run(
        [sys.executable, "-m", "svdag.cli", "export", str(source), "--to", "binvox",
         "--level-set"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert wrong.returncode == 2
    assert "--level-set" in wrong.stderr
